"""Kind codes of the estimator kernels and the layout of one estimate (``out``), shared by every kernel.

The wheel step of the compiled engine (``gateway.engine``) dispatches on these integers; the registry
(``gateway.estimators.ESTIMATORS``) maps names to classes, and each class to its kind.
"""
# Sin-Cos kernels
K_PHASE_FIT = 1
K_PHASE_KF = 2
K_SG = 3
K_SG_OFFLINE = 4
K_PLL = 5
# tone-wheel kernels
K_MT = 10
K_M = 11
K_T = 12
K_DLMT = 13
K_TSA = 14
K_TSA_NRLS = 15
K_NOTCH = 16

# slots of an estimate (float64 array of EST_SIZE)
EST_T = 0        # s, sensor time the value describes
EST_SPEED = 1    # rad/s
EST_ACCEL = 2    # rad/s^2, NaN when the method has none
EST_RADIUS = 3   # V, Sin-Cos radius at EST_T (NaN for encoders)
EST_STALE = 4    # 1.0 while an old value is held (no new information since the last estimate)
EST_SIZE = 5
