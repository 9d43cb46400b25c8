"""The star scanner's sequential filter: EKF/UKF tracking transit by transit, RTS smoother."""
