"""deflect: effective joint angles of a deflected robot from encoders, IMUs and markers.

The numerical core (``distributions``, ``quat``, ``kinematics``, ``sensors``' terms, ``filter``,
``noise``, ``attitude``, ``calibration``, ``baselines``, ``simulate``) imports no I/O, CLI or
plotting library; recordings are read and written in ``deflect_cli.io``, the commands in
``deflect_cli.commands`` call ``deflect_cli.pipeline`` and write through ``deflect_cli.report``.
"""

import os as _os

__version__ = "0.1.0"

# One BLAS thread unless the user says otherwise: deflect's matrices are small (a calibration's
# Jacobian is ~3000×30), where OpenBLAS's threads cost more than they give — SVDs 50× slower
# measured on a loaded 2-core machine. This runs before numpy is first imported by deflect (the
# package imports it lazily); the particle loops have their own setting, filter.threads.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

# numba's cache of the kernels in a directory of this version's kernel sources: numba alone
# would load a kernel compiled against another version of the kernels it calls
# (deflect_cli/kernelcache.py)
from deflect_cli.kernelcache import use_versioned_cache as _use_versioned_cache  # noqa: E402

_use_versioned_cache()

