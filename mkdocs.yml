site_name: cloudfit
docs_dir: docs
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
