"""Estimators every sensor problem shares: batch weighted least squares, the Kalman
update and RTS recursion, consistency statistics."""
