# The documentation site: `make docs` builds it into site/ (mkdocs build --strict: a broken
# link, a missing page or a docstring that fails to render fails the build; tests/test_docs.py
# runs it). Pages hold the manual's prose; tables, figures and docstrings are pulled in at
# build time (docs/_gen/hooks.py, pymdownx.snippets), never copied.
site_name: cotransport-env
site_description: Gymnasium and PettingZoo environments for multi-robot cooperative object transport
docs_dir: docs
site_dir: site
# Opened as files (site/index.html in a browser): page links end in .html, and Material's
# offline plugin bundles the search index into the pages.
use_directory_urls: false
strict: true
# The generated result files are included into the pages (pymdownx.snippets), not pages of
# their own; their figures are copied as they are.
exclude_docs: |
  _gen/
  /reference.md
  /results/**/*.md
  /paper/*.md

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - content.code.copy
    - search.highlight
  palette:
    scheme: default
  # no web fonts: an offline reader could not load them (the system's fonts are used)
  font: false

plugins:
  - search
  - offline
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            # static analysis (nothing is imported); the env pages show the env docstrings
            # as filled at import time, so docs/api/envs.md shows only their members
            extensions:
              - docs/_gen/griffe_markdown.py:MarkdownDocstrings
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            heading_level: 2
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]

hooks:
  - docs/_gen/hooks.py

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.details
  - pymdownx.snippets:
      # --8<-- "docs/results/study/overview.md" includes a generated file as it is
      base_path: [.]
      check_paths: true

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Getting started: index.md
  - Environments:
      - Overview: guide/environments.md
      - CoTransport-v1 (single): guide/env-single.md
      - Vector env: guide/env-vector.md
      - PettingZoo: guide/env-pettingzoo.md
      - TorchRL: guide/env-torchrl.md
      - BenchMARL task: guide/env-benchmarl.md
  - Scenarios: guide/scenarios.md
  - The baseline: guide/baseline.md
  - Training: guide/training.md
  - Benchmark: guide/benchmark.md
  - Speed: guide/speed.md
  - Validation: guide/validation.md
  - Extending:
      - The task, declared once: guide/task.md
      - Layout and extending: guide/extending.md
  - API reference:
      - cotransport_env: api/cotransport_env.md
      - Task declaration: api/task.md
      - Environments: api/envs.md
      - Baselines: api/baselines.md
      - Training: api/training.md
  - Changelog: changelog.md
