"""deflect: effective joint angles of a deflected robot from encoders, IMUs and markers.

The numerical core (``distributions``, ``quat``, ``kinematics``, ``sensors``, ``filter``,
``imu``, ``baselines``) imports no I/O, CLI or plotting library; readers and writers live in
``deflect_cli.io``, the commands in ``deflect_cli.cli`` on top of ``deflect_cli.pipeline``.
"""

__version__ = "0.1.0"
