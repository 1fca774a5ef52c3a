# How many trials a preparation endures: one trial repeated, a reference twitch between each.
metadata:
  name: fatigue_monitor
  version: "1.0"
  reproduces: >-
    Wongviriyawong 2007, sec. 3.4 ("due to fatigue, only a few trials were performed on each
    muscle"; trials about 5 minutes apart) and sec. 5.1.4 (potentiation and fatigue).
  description: >-
    A reference twitch, then eight repeats of [trial at G_n = 4, offset 0.1, 15 s; 5 min rest;
    reference twitch]. The twitch peaks track fatigue (and post-tetanic potentiation) across the
    session; the run aborts when a reference twitch falls below 70 % of the first, which tells
    how many trials the preparation allows before the experimental sets are planned.
defaults:
  gain: 4.0
  offset: 0.1
  delay_ms: 20.0
  initial_height_m: 1.2
  duration_s: 15.0
  pulse_width_ms: 0.2
abort:
  force_limit_n: 3.0
  fatigue: {min_fraction: 0.7}
steps:
  - {kind: twitch, reference: true, label: fatigue reference}
  - kind: repeat
    count: 8
    steps:
      - {kind: trial, label: monitored trial}
      - {kind: rest, duration_s: 300.0}
      - {kind: twitch, reference: true, label: fatigue reference}
