"""Estimators, registered by name (see `base.create`).

Importing this package imports every implementation, which registers it.
"""

from service.estimators import im_filters as _im_filters  # noqa: F401  (ekf, stf, stf-pso)
from service.estimators import pmsm_ekf as _pmsm_ekf  # noqa: F401  (pmsm-ekf, pmsm-ekf-mech)
from service.estimators.base import (  # noqa: F401
    ALGORITHM_IDS,
    Estimate,
    EstimateBatch,
    Estimator,
    EstimatorState,
    Sample,
    SampleBatch,
    create,
    default_name,
    names,
)
