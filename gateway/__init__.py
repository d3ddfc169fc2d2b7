"""can-gateway: wheel speed, acceleration and lock from Sin-Cos and tone-wheel sensor frames, on CAN."""
# No import here: a command that runs no engine (``--help``, ``check-config``, a bad argument) must not pay
# for numba (1 s). numba's cache directory is set by ``engine._jit``, which every kernel module imports for
# its decorator before it defines a kernel.
