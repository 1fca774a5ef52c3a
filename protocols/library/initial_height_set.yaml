# Third experimental set of the thesis: everything fixed except the initial (drop) height.
metadata:
  name: initial_height_set
  version: "1.0"
  reproduces: >-
    Wongviriyawong 2007, sec. 3.4 (third experimental set), Fig. 4-3 (simulation: y0/y_land =
    1.02-1.20 at gain 1, offset 0.01, steady apex about 673 mm) and Figs. 4-8/4-9 (experiment).
  description: >-
    Drops the hopper from five heights, y0 = 1.02, 1.05, 1.10, 1.15 and 1.20 x the 0.99 m landing
    height, with the reflex fixed, and shows that the steady apex does not depend on where it
    started (positive force feedback's emergent energy regulation). Offset 0.01 as in the thesis.
    Gain: the thesis's "gain 1" is run as G_n = 4, because under docs/design/model.md's normalisation
    (G_n = G*F_max) the thesis's 673 mm is reached only at G_n 3.5-4 (docs/design/model.md sec. 4 caveat);
    at G_n = 1, offset 0.01 this model hops irregularly at about 6 mm and collapses from 1.188 m,
    whereas G_n = 4 settles at 679-680 mm from every height. Offset 0.01 needs more VCM travel
    than +-3 mm under every coupling studied (docs/design/model.md sec. 8): check on the simulated rig before
    using tissue. Trials are 5 min apart against fatigue and potentiation (sec. 3.4), each preceded
    by a reference twitch; the run aborts when one falls below 70 % of the first.
defaults:
  gain: 4.0
  offset: 0.01
  delay_ms: 20.0
  duration_s: 15.0
  pulse_width_ms: 0.2
abort:
  force_limit_n: 3.0
  fatigue: {min_fraction: 0.7}
steps:
  - {kind: twitch, reference: true, label: fatigue reference}
  - kind: set
    label: initial height
    values:
      initial_height_m: [1.0098, 1.0395, 1.089, 1.1385, 1.188]
    between:
      - {kind: rest, duration_s: 300.0}
      - {kind: twitch, reference: true, label: fatigue reference}
