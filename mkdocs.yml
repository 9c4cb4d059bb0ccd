# The documentation site: `make docs` builds it into site/ with warnings as errors (CI does, through
# tests/test_docs.py). Pages are Markdown under docs/; the CLI reference is generated from the parser and the
# results pages from results/ at build time (docs/hooks/generated.py); the API reference from the docstrings
# (mkdocstrings).
site_name: seqampc
site_description: Safe learning-based nonlinear MPC - robust NMPC experts, datasets, AMPC / Seq-AMPC policies, the safety wrapper
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
hooks:
  - docs/hooks/generated.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Bring your own system: own-system.md
  - User guide:
      - Systems: guide/systems.md
      - Robust design: guide/design.md
      - Expert: guide/expert.md
      - Datasets: guide/datasets.md
      - Policies and training: guide/training.md
      - Safety wrapper: guide/safety.md
      - Deployment: guide/deployment.md
      - Evaluation and study: guide/study.md
  - Formats and identity: formats.md
  - CLI reference: cli.md
  - API reference: api.md
  - Results:
      - Overview: results.md
      - The study's report: results/REPORT.md
      - The ablation's report: results/ABLATION.md
  - Changelog: changelog.md
