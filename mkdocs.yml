# The user guide: `pip install -e '.[docs]'`, then `mkdocs build --strict` (site/) or `mkdocs serve`.
# tests/test_docs.py builds it strictly: no warning, no broken link or anchor.
site_name: masfdi
site_description: H2/H- distributed fault detection and isolation for heterogeneous multi-agent systems, as FMI 2.0 co-simulation FMUs
docs_dir: docs
site_dir: site
theme:
  name: mkdocs
  navigation_depth: 3
hooks:
  - tools/docs_hooks.py   # the package's installed layout, for the API reference
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          options:
            docstring_style: numpy
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_signature_annotations: true
            separate_signature: true
            heading_level: 3
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
validation:
  nav:
    omitted_files: info      # pages added by others show up in the build before they are in the nav
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Running it:
      - What the main job shows: results.md
      - Commands: commands.md
      - Outputs: outputs.md
      - Python API: python-api.md
      - API reference: api.md
      - Campaigns: campaigns.md
      - The batched engine: batch.md
  - Your network:
      - The network spec: spec.md
      - Bring your own plant FMU: own-plants.md
      - Model error: model-error.md
      - Embedding the FDI network in your system: embedding.md
      - From your system to FDI: from-your-system.md
  - How it works:
      - The method: method.md
      - Thresholds, detection and isolation: detection.md
      - Decisions and their certified range: decisions.md
      - The FMUs and the co-simulation: fmus.md
      - Architecture: architecture.md
  - Other FMI tools:
      - Plugging the FMUs into FMI tools: fmi-tools.md
      - Non-Python hosts: non-python-hosts.md
      - Native FMUs: native-fmus.md
      - libcosim notes: libcosim-notes.md
      - Conformance kit: conformance.md
  - Benchmarks: benchmarks.md
