# The documentation site: `make docs` (mkdocs build --strict) -> site/.
site_name: physafe
site_description: Safe reinforcement learning with physics-informed safety penalties
repo_name: physafe
docs_dir: docs
strict: true
# docs/results/NAME/*.md are included into results.md (pymdownx.snippets), not pages; the
# figures beside them are copied as usual.
exclude_docs: |
  results/**/*.md
  results/*.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: blue grey

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - The paper's experiment: paper-experiment.md
      - Model vs plant and identification: model-and-identification.md
      - The shield: shield.md
      - Baselines and sweeps on Ray: sweeps.md
      - Stable-Baselines3: sb3.md
      - The rig: rig.md
  - Results: results.md
  - Benchmarks: benchmarks.md
  - Developing: developing.md
  - API reference:
      - Overview: api/index.md
      - physafe: api/physafe.md
      - dynamics: api/dynamics.md
      - envs: api/envs.md
      - safety: api/safety.md
      - shield: api/shield.md
      - ppo: api/ppo.md
      - controllers: api/controllers.md
      - identification: api/identification.md
      - sb3: api/sb3.md
      - config: api/config.md
      - training: api/training.md
      - evaluation: api/evaluation.md
      - studies: api/studies.md
      - reporting: api/reporting.md
      - io: api/io.md
      - rig: api/rig.md

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format
  - pymdownx.details
  - pymdownx.snippets:
      # --8<-- "bench/results/env.md" includes a repository file (paths from the root);
      # a missing file fails the build.
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
