# The documentation site: `mkdocs build --strict` (pip install '.[docs]'); the home page is
# README.md and the API reference is generated from the docstrings (tools/site/hooks.py).
# tests/test_docs_site.py builds it with warnings as errors.
site_name: diffdrive
site_description: Differential-drive robot simulation, state estimation and bioinspired backstepping control, batched.
docs_dir: docs
site_dir: site
# pages as .html files, so that the built site reads from disk (file://) as well as served
use_directory_urls: false
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: indigo

hooks:
  - tools/site/hooks.py

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
  - attr_list
  - md_in_html
  - pymdownx.superfences
  - pymdownx.highlight:
      use_pygments: true

plugins:
  - search
  - autorefs:
      resolve_closest: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            extensions:
              - tools/site/roles.py:SphinxRoles
            docstring_style: google
            docstring_options:
              ignore_init_summary: true
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_submodules: false
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            show_symbol_type_heading: true
            show_symbol_type_toc: true

nav:
  - Home: index.md
  - Tutorial: tutorial.md
  - Scenarios: scenario.md
  - Presets: presets.md
  - Python API guide: api.md
  - Architecture: architecture.md
  - One step: step.md
  - Model: model.md
  - Logs: logs.md
  - Distributed runs: distributed.md
  - Performance: performance.md
