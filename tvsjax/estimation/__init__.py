"""State and parameter estimators that run on the car's own sensor signals: the UKF for
sideslip and tire forces (`ukf`), road friction from normalised cornering stiffness
(`friction`, with its log reader `friction_logs` and the adaptive controller loop `adaptive`)."""
