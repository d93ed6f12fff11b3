site_name: nesjax
site_description: Simulate, analyse and design nonlinear energy sinks on flexible structures, in JAX
repo_url: https://github.com/nesjax/nesjax
docs_dir: docs
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
hooks:
  - docs/hooks.py
plugins:
  - search
  - mkdocs-jupyter:
      execute: false
      include: ["notebooks/*.ipynb"]
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            heading_level: 3
            members_order: source
            filters: ["!^_"]
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The model: model.md
  - Any structure: systems.md
  - The integrator: integrator.md
  - Efficiency maps: maps.md
  - Running on a cluster: cluster.md
  - Design and gradients: design.md
  - Time-frequency analysis: analysis.md
  - Frequency-energy plots: fep.md
  - Forced response (FRC): frc.md
  - Reproducing the paper: reproduce.md
  - Reproduction report: reproduce/report.md
  - Performance: performance.md
  - Configuration: configuration.md
  - Extending nesjax: extending.md
  - Notebooks:
      - Getting started: notebooks/01_getting_started.ipynb
      - Maps and design: notebooks/02_maps_and_design.ipynb
      - Time-frequency analysis: notebooks/03_time_frequency.ipynb
      - Any structure: notebooks/04_any_structure.ipynb
      - Forced response: notebooks/05_forced_response.ipynb
  - API reference: api.md
  - Changelog: changelog.md
