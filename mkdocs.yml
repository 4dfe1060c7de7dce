# The docs site: `make docs` builds it into site/; tests/test_docs.py builds it with --strict.
site_name: vfd-hal
site_description: Visual-force surface tracking and force/structured-light discontinuity detection
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      toggle: {icon: material/brightness-7, name: Dark mode}
    - scheme: slate
      toggle: {icon: material/brightness-4, name: Light mode}

# Fail the strict build on anything that would leave a reader stranded.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Bringing up a real cell: bring-up.md
  - Cell configs and scenarios: config.md
  - A new cell layout (task, health): task.md
  - Config limits: config-limits.md
  - Calibration: calibration.md
  - Architecture: architecture.md
  - The paper's method: method.md
  - The light path: light.md
  - Backends:
      - backends/index.md
      - mock: backends/mock.md
      - pybullet: backends/pybullet.md
      - pa10: backends/pa10.md
      - ati-netcan: backends/ati-netcan.md
      - robotous-rft (plugin): backends/robotous-rft.md
      - photonfocus: backends/photonfocus.md
      - lasiris: backends/lasiris.md
  - Real drivers and protocols: drivers.md
  - Hardware in the loop: hil.md
  - Simulation and renderers: sim.md
  - Processes and real time: realtime.md
  - Security: security.md
  - Live view (Foxglove): live-view.md
  - Replay: replay.md
  - ROS 2: ros2.md
  - Device lifecycle: lifecycle.md
  - Writing a backend: writing-a-backend.md
  - Transport and wire format: transport.md
  - summary.json and run statuses: summary.md
  - CLI reference: cli.md
  - Benchmarks: benchmarks.md
  - Troubleshooting and limitations: troubleshooting.md
  - API reference:
      - reference/index.md
      - vfd_hal: reference/vfd_hal.md
      - vfd_hal.device: reference/device.md
      - vfd_hal.errors: reference/errors.md
      - vfd_hal.registry: reference/registry.md
      - vfd_hal.types: reference/types.md
      - vfd_hal.messages: reference/messages.md
      - vfd_hal.transport: reference/transport.md
      - vfd_hal.codec: reference/codec.md
      - vfd_hal.fusion:
          - force: reference/fusion/force.md
          - glr_threshold: reference/fusion/glr_threshold.md
          - light: reference/fusion/light.md
          - triangulation: reference/fusion/triangulation.md
          - step_edge: reference/fusion/step_edge.md
          - ring_kernels: reference/fusion/ring_kernels.md
          - tracking: reference/fusion/tracking.md
          - gate: reference/fusion/gate.md
      - vfd_hal.control:
          - interaction: reference/control/interaction.md
          - visual_force: reference/control/visual_force.md
          - features: reference/control/features.md
          - trajectory: reference/control/trajectory.md

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]            # griffe reads the sources statically: nothing is imported
          options:
            docstring_style: google
            show_source: false
            show_root_heading: false
            heading_level: 2
            members_order: source
            merge_init_into_class: true
            separate_signature: false   # true formats every signature with a ruff subprocess (slow)
            show_signature_annotations: true
            show_if_no_docstring: false
            filters: ["!^_"]

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.superfences
