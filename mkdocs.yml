site_name: cloudfit
docs_dir: docs
theme:
  name: material
  features: [navigation.sections, content.code.copy]
plugins:
  - search
  # the tutorial is a notebook (jupytext markdown, docs/tutorial.md) that every build executes in a
  # fresh kernel, its outputs shown on the page; a failing cell fails the build. No cache: the cache
  # key is the notebook's text only, so a cached page would hide a library change that breaks it.
  - mkdocs-jupyter:
      include: [tutorial.md]
      execute: true
      allow_errors: false
      cache: false
      include_source: true
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            docstring_style: google
            # the docstrings group parameters ("a, b: ...") and state types in words with units
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_root_heading: true
            heading_level: 3
            members_order: source
markdown_extensions:
  - admonition
  - tables
nav:
  - Home: index.md
  - Quick start: quickstart.md
  - Scene format: scene-format.md
  - Model:
      - Density (metaballs): density.md
      - Cloud modelling: modelling.md
      - Phase functions: phase.md
      - Sun light and ray marching: rendering.md
      - Multiple scattering: multiple-scattering.md
      - Sky, ground and aerial perspective: sky.md
      - Monte Carlo reference: reference.md
  - Fitting: fitting.md
  - Synthetic data: dataset.md
  - Performance: performance.md
  - Tutorial notebook (render, gradient, fit): tutorial.md
  - API reference: api.md
  - Data:
      - Order fractions: data/order_fractions.md
