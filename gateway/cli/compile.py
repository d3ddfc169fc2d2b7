"""``can-gateway compile``: compile the engine into numba's cache now, so that the service's first start
after an install or an upgrade is a cached start (seconds) instead of a compile (a minute here, several on
a small ARM board). ``scripts/bootstrap`` runs it after every install; a unit can run it as
``ExecStartPre=`` into its ``NUMBA_CACHE_DIR``. A cache of another version of the engine's source is in
another directory and never used; a cache numba cannot load (another CPU) is compiled again, no crash."""
from __future__ import annotations

import click

from .common import config_option, make_config, wheel_option


@click.command("compile")
@config_option
@wheel_option
def command(config_file, wheels):
    """Compile (or load from the cache) every compiled entry point of the engine, and say where it is kept."""
    cfg = make_config(config_file, wheels)
    from ..core import GatewayCore
    from ..engine._jit import cache_dir
    seconds = GatewayCore(cfg).warm_up()
    click.echo(f"engine ready in {seconds:.1f} s; machine code cached in {cache_dir()}")
