"""IMU attitude stages: raw gyro + accelerometer samples to orientations in a gravity-aligned
world frame (z up, arbitrary yaw).

A stage is a function ``stage(imu: ImuSeries, gain) -> (PoseSeries, StreamCounts)``: one
orientation per input sample (``position`` NaN), re-initialisations counted by reason. The
IMU sensor kind (:mod:`deflect_cli.sensors.imu`) picks one by ``imu.NAME.orientation``.
"""
