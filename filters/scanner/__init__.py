"""The star scanner's sequential filter: EKF/UKF tracking transit by transit, RTS smoother.

The pieces: :mod:`.state` (layout, state, process noise, settings), :mod:`.sky` (source directions),
:mod:`.measurement` (the transit residual and its gradients), :mod:`.candidates` (predicted transits),
:mod:`.set_pass` (association of a data set's pulses), :mod:`.kalman_kernel` (the compiled Kalman recursion),
:mod:`.filter` and :mod:`.records` (a segment's state and records), :mod:`.tracker` (segments, acquisition,
divergence bookkeeping), :mod:`.results` (the result, the smoother) and :mod:`.scan_engine`, the one engine that
runs them over a tape or a stream. docs/sequential.md has the model and the module of each piece.
"""
