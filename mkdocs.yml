# The documentation site: `make docs` builds it into site/ with --strict (every warning is an error).
site_name: bev360
site_description: Bird's-eye-view mapping from a single 360° dual-fisheye camera
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            # Several docstrings document two related arguments on one line ("grid, camera: ..."); griffe reads
            # such a line as one parameter that is not in the signature. Shown as written, not warned about.
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: false
            show_submodules: false
            members_order: source
            filters: ["!^_"]
validation:
  links:
    anchors: warn
nav:
  - Home: index.md
  - Using bev360:
      - commands.md
      - sweeps.md
      - devices.md
      - distillation.md
      - cluster.md
      - portable-weights.md
  - Results and reliability:
      - results.md
      - reliability.md
      - validation.md
  - Design:
      - architecture.md
      - reference.md
  - API:
      - api/geometry.md
      - api/data.md
      - api/models.md
      - api/losses.md
      - api/metrics.md
      - api/record.md
      - api/inference.md
      - api/report.md
      - api/viz.md
      - api/registry.md
      - api/errors.md
