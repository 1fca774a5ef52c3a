site_name: hilctl
site_description: A real-time hardware-in-the-loop controller for a frog-muscle rig
docs_dir: docs
site_dir: site
strict: true
use_directory_urls: false

theme:
  name: mkdocs
  highlightjs: false    # nothing fetched from a CDN: the site works offline
  navigation_depth: 3

markdown_extensions:
  - toc:
      permalink: true
  - attr_list
  - tables
  - fenced_code
  - admonition

validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

nav:
  - Home: index.md
  - User guide:
      - Getting started: guide/index.md
      - The operator service: guide/service.md
      - Trials and the real-time loop: guide/trials.md
      - Experiment protocols: guide/protocols.md
      - A study, the thesis's campaign: guide/study.md
      - The simulated preparation and calibration: guide/calibration.md
      - Analysis and reports: guide/analysis.md
      - Export and notebooks: guide/export.md
      - Sweeps: guide/sweeps.md
      - A real rig: guide/real-rig.md
      - A CANopen bench: guide/bench-canopen.md
  - Reference:
      - CLI: reference/cli.md
      - HTTP API: reference/http-api.md
      - Rig configuration (TOML): reference/rig-toml.md
      - CAN frames: reference/can-frames.md
      - CANopen rigs: reference/canopen.md
      - Serial stimulator frames: reference/stimulator.md
      - The simulated rig (rig-sim): reference/rig-sim.md
      - Loop command channel: reference/loop-commands.md
      - MCAP channels: reference/mcap.md
      - Trial registry: reference/registry.md
  - Design:
      - The model: design/model.md
      - Architecture: design/architecture.md
      - The HIL split study: design/hil-split.md
  - Reliability: reliability.md
  - Known limits: known-limits.md
  - Performance log: performance.md
