site_name: tclfleet
site_description: Demand response with thermostatically controlled loads — distributed averaging, a coordinator, a population simulator, firmware.
docs_dir: docs
site_dir: site
exclude_docs: |
  gen_tables.py
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - search.highlight
    - content.code.copy
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    # pages link to the repository's own READMEs and PROTOCOL.md, outside docs/: tests/test_docs.py checks
    # that each of them exists; anchors inside the site are checked here (strict) and there
    not_found: info
    anchors: warn
    absolute_links: info
    unrecognized_links: info
nav:
  - Home: index.md
  - Installing: install.md
  - Concepts and the paper:
      - The law in one page: concepts.md
      - Regulation: regulation.md
      - Weather and an afternoon: weather.md
      - Reproducing the paper: reproduce.md
  - Simulator: simulator.md
  - Fleet harness and scenarios:
      - Fleet harness: fleet.md
      - Dashboard: dashboard.md
      - Metrics, logs and reports: observability.md
  - Agents and protocol: agents.md
  - A real thermostat: thermostat.md
  - Coordinator:
      - Coordinator: coordinator.md
      - OpenADR 2.0b: openadr.md
      - MQTT gateway and Home Assistant: gateway.md
  - Firmware: firmware.md
  - Deploy: deploy.md
  - Security: security.md
  - Benchmarks and figures: benchmarks.md
  - Reference:
      - CLI and exit codes: cli.md
      - Schema reference: schema.md
