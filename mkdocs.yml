site_name: tanklab
site_description: A virtual two-tank process-control lab - an HC900 soft-PLC over Modbus/TCP, an HMI, and a TD3 agent that tunes the PID.
repo_name: tanklab
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
    - search.highlight
  palette:
    scheme: slate
    primary: indigo
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [docs/snippets]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
exclude_docs: |
  snippets/
nav:
  - Home: index.md
  - Tutorials:
      - The virtual lab in five minutes: tutorials/virtual-lab.md
      - Tune your HC900 level loop safely: tutorials/tune-hc900.md
      - Reproduce the paper: tutorials/reproduce.md
      - An SB3 agent on the Gymnasium env: tutorials/sb3.md
      - A sweep on a Ray cluster: tutorials/ray-sweep.md
      - Modbus/TCP Security with roles: tutorials/security.md
  - How-to:
      - Tune a loop (SIMC, relay, RL): how-to/tune.md
      - Record process data: how-to/record.md
      - Write an experiment file: how-to/experiment-file.md
      - Use a site register map: how-to/site-map.md
      - Tune from the historian: how-to/historian.md
      - Set up the compose lab: how-to/compose.md
      - Troubleshooting: how-to/troubleshooting.md
  - Reference:
      - Command line: reference/cli.md
      - Configuration: reference/config.md
      - Register map: reference/registers.md
      - Python API: reference/api.md
  - Explanation:
      - Architecture: explanation/architecture.md
      - The agent's design: explanation/agent.md
      - Deviations from a real HC900: explanation/hc900.md
      - Benchmarks: explanation/benchmarks.md
      - Lab notebook (design notes): design-notes.md
