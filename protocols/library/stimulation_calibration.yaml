# The stimulation calibration done on each preparation before the experimental sets.
metadata:
  name: stimulation_calibration
  version: "2.0"
  reproduces: >-
    Wongviriyawong 2007, sec. 3.3.2 and 3.4: tetanic fusion frequency (Fig. 3-5: 30, 50, 70,
    100 and 110 pps, 0.2 ms pulses at 10 V, 0.2 s window) and the pulse-amplitude sweep
    (5-10 V until the force stops rising; Fig. 3-6: 80 pps, 0.2 ms).
  description: >-
    Isometric, at the reference length. A first twitch checks the nerve contact. Then tetani at
    30, 50, 70, 100, 110 and 120 pps (0.2 s trains, 10 V, 0.2 ms) find the fusion frequency, and
    80 pps trains from 1.5 to 10 V trace the recruitment curve up to the amplitude beyond which
    the force no longer rises (maximal activation; the thesis's sweep is its 5-10 V end). The
    thesis gives no rest between contractions; 60 s between contractions and 2 min between the
    sweeps are this protocol's choice. Time to peak, rise, relaxation, peak force, plateau and
    ripple of every contraction go to the registry, and the run's calibration (the curves and
    the preparation model fitted to them) to calibration.json and the registry.
defaults:
  pulse_width_ms: 0.2
  amplitude_v: 10.0
abort:
  force_limit_n: 3.0
steps:
  - {kind: twitch, label: nerve contact}
  - {kind: rest, duration_s: 60.0}
  - kind: force_frequency
    label: tetanic fusion
    rates_pps: [30, 50, 70, 100, 110, 120]
    train_s: 0.2
    rest_s: 60.0
  - {kind: rest, duration_s: 120.0}
  - kind: amplitude
    label: amplitude sweep
    amplitudes_v: [1.5, 2, 2.5, 3, 3.5, 4, 4.5, 5, 6, 8, 10]
    rate_pps: 80
    train_s: 0.2
    rest_s: 60.0
