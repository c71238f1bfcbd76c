site_name: apfjax
site_description: A JAX-vectorised batch planner for parameter sweeps of the adaptive artificial potential field method
docs_dir: docs
exclude_docs: |
  *.py
hooks:
  - docs/hooks.py
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Using apfjax:
      - Commands: commands.md
      - Sweep files: sweep-files.md
      - Run folders: run-folders.md
      - Reports and recordings: reports-and-recordings.md
      - Comparing: comparing.md
      - BARN worlds: barn.md
      - Execution: execution.md
  - The method:
      - The method: method.md
      - Shortest-path reference: shortest-path-reference.md
      - Numerics: numerics.md
  - Python API: python-api.md
  - Performance: performance.md
  - Development: development.md
markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 4
            members_order: source
            show_signature_annotations: true
            separate_signature: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
