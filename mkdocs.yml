# The documentation site: `mkdocs build --strict` (tests/integration/test_docs.py builds it).
site_name: cmda
site_description: Centralized MPC with distributed adaptation, a networked control runtime over Eclipse Zenoh
docs_dir: docs
exclude_docs: |
  hooks.py
hooks:
  - docs/hooks.py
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
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocs-jupyter:
      execute: false
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
nav:
  - Home: index.md
  - Tutorials:
      - "Wing rock: adaptive vs tube MPC": tutorials/wingrock_reproduce.ipynb
      - "CSTR: a sweep over Γ": tutorials/cstr_gamma_sweep.ipynb
      - "A live run in Rerun's notebook viewer": tutorials/live_viewer.ipynb
  - Python API: api.md
  - Scenarios:
      - Guide: scenarios.md
      - Schema (generated): schema.md
      - "Interacting agents: couplings": coupling.md
  - Protocol: protocol.md
  - Architecture: architecture.md
  - Reproduction: reproduction.md
  - Performance: performance.md
  - Link emulation: netem.md
  - Dashboard: dashboard.md
  - Deployment: deployment.md
  - Security: security.md
  - Reliability: reliability.md
