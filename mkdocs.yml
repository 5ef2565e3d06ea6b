site_name: twipjax
site_description: Differentiable, batched simulation and anti-slip control of two-wheeled inverted pendulum robots, in JAX.
repo_name: twipjax
strict: true
docs_dir: docs
exclude_docs: |
  hooks.py
  griffe_rst.py
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow
  palette:
    - scheme: default
      primary: indigo
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
hooks:
  - docs/hooks.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            extensions:
              - docs/griffe_rst.py:RstToMarkdown
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            show_signature_annotations: true
            separate_signature: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Put it on your robot: robot.md
  - Guides:
      - Models and conventions: guide/models.md
      - Linear analysis: guide/linear.md
      - Sensing and the tolerance study: guide/sensing.md
      - Paper reproduction: guide/reproduction.md
      - MJX and native MuJoCo: guide/mujoco.md
      - Monte-Carlo robustness: guide/monte_carlo.md
      - Gradient tuning: guide/tuning.md
      - The frozen controller and the C header: guide/frozen.md
      - Write your own controller: guide/controllers.md
      - Beyond the paper: guide/beyond.md
  - Benchmarks: benchmarks.md
  - API reference:
      - Overview: api/index.md
      - twipjax.dynamics: api/dynamics.md
      - twipjax.control: api/control.md
      - twipjax.optimize: api/optimize.md
      - Closed loop, scenarios, smoothing, JSON: api/core.md
  - Contributing: contributing.md
  - Changelog: changelog.md
