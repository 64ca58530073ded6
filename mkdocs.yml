site_name: saddlepath
site_description: Risk-minimizing two-player zero-sum stochastic differential games, solved online by path integral control, in JAX
docs_dir: docs
# the run stores are data for --report-only and --resume, not pages
exclude_docs: |
  *.jsonl.gz
  *.jsonl

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            filters: ["!^_"]
            heading_level: 3

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Your own game: your-own-game.md
  - Command line: cli.md
  - Closed loops: closed-loop.md
  - Importance sampling: importance-sampling.md
  - Reliability verdict: verdict.md
  - Risk and η: risk.md
  - Time step: time-step.md
  - PDE references: pde.md
  - Many dimensions: high-dimensions.md
  - Robots in an arena (12-D): arena.md
  - Beyond Assumption 1: iterative.md
  - Engine design: engine.md
  - Results: results.md
  - Benchmarks: benchmarks.md
  - Experiments on Ray: cluster.md
  - Extending: extending.md
  - Dependencies: dependencies.md
  - API reference: api.md
