"""Estimators, registered by name (see `base.create`).

Importing this package imports every implementation, which registers it.
"""

from fluxtrack.estimators.im import filters as _im_filters  # noqa: F401  (ekf, stf, stf-pso)
from fluxtrack.estimators.pmsm import ekf as _pmsm_ekf  # noqa: F401  (pmsm-ekf, pmsm-ekf-mech)
from fluxtrack.estimators.base import Estimator, create, default_name, names

__all__ = ["Estimator", "create", "default_name", "names"]
