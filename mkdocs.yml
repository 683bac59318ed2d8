# The documentation site: docs/ as pages, the API reference from the docstrings (mkdocstrings).
# `make docs` builds it into site/; tests/test_docs.py builds it with --strict.
site_name: rpca_torch
docs_dir: docs
site_dir: site
theme: readthedocs
nav:
  - Home: index.md
  - The method: method.md
  - Reproducing the paper: paper.md
  - Beyond the paper: beyond_the_paper.md
  - Python API: api.md
  - API reference: reference.md
  - Coming from PyTorch3D, PyG, Open3D: coming_from.md
  - Command line: cli.md
  - Tiled surveys and clusters: surveys.md
  - Benchmarks: benchmarks.md
  - Gallery: gallery.md
  - Design notes: design.md
  - Generated pages:
      - Quality: quality.md
      - Sharp edges: edges.md
      - Speed: speed.md
      - k="auto": auto_k.md
      - Noise-ratio rules: beyond.md
      - Neighbour search: knn_backends.md
      - Normals: normals.md
      - Outliers: outliers.md
      - Adaptive k: adaptive_k.md
      - Tiled surveys: tiles.md
      - Two defaults: choices.md
      - The learned filter: learned.md
      - RPCANet, the learned preset: rpcanet.md
      - The denoiser as a layer: layer_task.md
markdown_extensions:
  - tables
  - toc:
      permalink: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            heading_level: 3
