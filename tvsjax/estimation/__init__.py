"""State estimators from logged channels (UKF for sideslip and tire forces: `ukf`)."""
