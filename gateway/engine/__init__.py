"""The gateway engine: one compiled implementation of every per-frame rule, fed in chunks of any size.

``Engine(config, db, calibration)`` builds the state arrays from the configuration, the DBC (through
cantools, the one reader of it) and the calibration; after that every frame goes through the compiled
stages of ``docs/engine.md`` (decode -> the wheel's step -> due outputs -> encode), entered once each:

* ``feed(ts, arb_id, flags, dlc, dlen, data)`` / ``process_table(FrameTable)``: frames in arrival order, each
  preceded by the quiet-bus timer rule - the daemon's socket drains and ``replay``'s log chunks;
* ``on_message(msg)``: one frame without the timer rule; ``on_time(now)``: the timer alone;
* ``on_frames(msgs)`` / ``on_table(FrameTable)``: the same, outputs as python-can messages (the daemon).

Outputs come back as arrays (``feed``) or ``can.Message`` lists; the same frames whatever the chunking.
"""

# The package is imported by the estimator kernels (for ``_jit``) while the estimators package itself is
# still loading, so the API that needs the estimators is imported on first use.
__all__ = ["Engine", "WheelView"]


def __getattr__(name):
    if name in __all__:
        from . import api
        return getattr(api, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
