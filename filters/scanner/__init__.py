"""The star scanner's sequential filter: EKF/UKF tracking transit by transit, RTS smoother.

Shared by both engines: :mod:`.state` (layout, state, process noise, settings), :mod:`.sky` (source
directions), :mod:`.measurement` (the transit residual and its gradients), :mod:`.kalman_kernel` (the compiled
Kalman recursion) and :mod:`.results` (the result, the smoother). The per-pulse engine: :mod:`.gentime`,
:mod:`.filter`, :mod:`.tracker`. The batched whole-tape engine: :mod:`.candidates`, :mod:`.set_pass`,
:mod:`.records`, :mod:`.scan_engine`. docs/sequential.md has the model and the module of each piece.
"""
