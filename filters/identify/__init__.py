"""Lost-in-space identification (SCAT, seed 001 Chapter 3 II): raw pulses to labelled transits.

The SCAT pipeline of seed 001, Chapter 3 I.B (Figure 3-4, Table 3-II), with the extensions of
issue 3, a module per step:

1. PERIOD (:mod:`.period`): histogram of the differences between pulse times that fall inside
   the configured period bounds (bin PERSLT = 50 us); the mean of the fullest bin, then refined
   per data set by a joint least-squares fit of every repeating peak, ``t = c_k + P n`` (to ~1e-7
   relative on 25 scans).
2. MODULO (:mod:`.folding`): per data set, fold modulo the period and detect peaks (clusters of
   folded pulses in a sliding window ~3 sigma wide), with a statistical threshold: a Poisson tail
   on the measured background, so that a noise peak per set is rare (THRESH of Table 3-II made
   adaptive).
3. SIMAT (:mod:`.triplets`): triplets of peaks whose spacings fit the slit geometry
   (:mod:`.geometry`: spacing bounds from the field of view, spacing 2-3 predicted from spacing
   1-2, not merely equal), wrapping past azimuth zero.
4. IDONT (:mod:`.triplets`): each triplet's co-latitude z from the slit-1/slit-3 spacing and its
   azimuth about the spin axis (relative to the set's azimuth origin) from the three slits, by the
   closed-form crossing geometry of :class:`spintrack.models.sensors.slit_scanner.SlitScanner`.
5. LINK (:mod:`.link`, with the catalogue pool and pair table of :mod:`.pool`): the inter-triplet
   separations (independent of the axis) matched against a sorted, cached table of catalog pair
   separations (whole sky, as lost-in-space star trackers do), closed triangles with the right
   handedness, ranked by RMS; then a two-star match when only two triplets exist. Each candidate
   is turned into an attitude (Kabsch), refined by a small least-squares fit (axis, azimuth
   origin, sigma, epsilon) and verified GENTIME-style (:mod:`.attitude_fit`): every catalog
   source's transits are predicted and the candidate is kept only if enough predictions are
   confirmed by observed peaks and no other candidate comes close.
6. Labelling: by default after a batch refinement on the raw pulses, by posterior likelihood
   (:mod:`.likelihood`, steps 8-13); otherwise on the fold (:mod:`.labelling`): every peak
   matched to a prediction, the Moon's trailing-edge egress (pulse centre + width/2, Chapter 2 E),
   the rest noise; transit-time conflicts (two predictions within a rotational slit width) are
   reported.

:mod:`.pipeline` runs the steps on a tape (:func:`~spintrack.filters.identify.pipeline.identify_tape`);
:mod:`.starting_values` turns an identification into the batch solver's start. This package
imports none of its modules: ``import spintrack.filters.identify.pipeline`` for the work.
"""
