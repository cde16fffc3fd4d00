# The documentation site: `.venv/bin/mkdocs build --strict` (CI runs it after the tests).
# The CLI reference and the committed results are added at build time by scripts/mkdocs_hooks.py.
site_name: slfm
site_description: An evaluation harness for source-intervenable flow-matching policies (SL-FM)
docs_dir: docs
site_dir: site

theme:
  name: material
  font: false  # no web fonts fetched: the site reads offline
  features:
    - navigation.indexes
    - navigation.sections
    - content.code.copy
    - search.highlight

hooks:
  - scripts/mkdocs_hooks.py

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

# --strict turns each of these into a failed build
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

nav:
  - Home: index.md
  - Concepts: concepts.md
  - Tasks: tasks.md
  - Methods and plugins: methods.md
  - Configuration: configuration.md
  - Same-prefix protocol: protocol.md
  - Route control: control.md
  - Sweeps: sweeps.md
  - Videos: videos.md
  - Reproducibility: guarantees.md
  - Results:
    - results/index.md
    - Result tables: results/tables.md
    - "Avoiding, cpu preset":
      - Summary: results/avoiding-d3il.md
      - Report: results/avoiding-d3il/report.md
      - Scorecard: results/avoiding-d3il/reproduction.md
    - "Avoiding, paper preset": results/avoiding-d3il-paper.md
    - "Paper preset seed 1 on AVX2":
      - Summary: results/avoiding-d3il-paper-s1-avx2.md
      - Report: results/avoiding-d3il-paper-s1-avx2/report.md
      - Scorecard: results/avoiding-d3il-paper-s1-avx2/reproduction.md
    - "Paper preset on one CPU kind":
      - Summary: results/avoiding-d3il-paper-avx2.md
      - Report: results/avoiding-d3il-paper-avx2/report.md
      - Scorecard: results/avoiding-d3il-paper-avx2/reproduction.md
    - "One CPU kind: control and sensitivity":
      - Summary: results/avoiding-d3il-avx512.md
      - Report: results/avoiding-d3il-avx512/report.md
      - Scorecard: results/avoiding-d3il-avx512/reproduction.md
    - "cpu seed 0 on AVX2":
      - Summary: results/avoiding-d3il-rerun.md
      - Report: results/avoiding-d3il-rerun/report.md
      - Scorecard: results/avoiding-d3il-rerun/reproduction.md
    - "Handle vs source noise at equal budget":
      - Summary: results/avoiding-d3il-interfaces.md
      - Report: results/avoiding-d3il-interfaces/report.md
      - Scorecard: results/avoiding-d3il-interfaces/reproduction.md
    - "One setting changed": results/avoiding-d3il-settings.md
    - "Source separation": results/avoiding-d3il-sources.md
    - "Intervention window":
      - Summary: results/avoiding-d3il-window.md
      - "Report, window 1": results/avoiding-d3il-window/window1/report.md
      - "Report, window 10": results/avoiding-d3il-window/window10/report.md
    - "Diffusion Policy, 1000 epochs": results/avoiding-d3il-dp.md
    - "Diffusion Policy, EMA": results/avoiding-d3il-dp-ema.md
    - "Diffusion Policy, seed 0 to 3000 epochs":
      - Summary: results/avoiding-d3il-dp-length.md
      - Report: results/avoiding-d3il-dp-length/report.md
    - "Diffusion Policy, 3000 epochs": results/avoiding-d3il-dp-3000.md
    - "Diffusion Policy, 4000 epochs": results/avoiding-d3il-dp-4000.md
    - "Diffusion Policy, 5000 epochs": results/avoiding-d3il-dp-5000.md
    - "Avoiding, point mass":
      - Summary: results/avoiding-pointmass.md
      - Report: results/avoiding-pointmass/report.md
      - Scorecard: results/avoiding-pointmass/reproduction.md
    - "Crossing diagnostic":
      - Summary: results/crossing.md
      - Report: results/crossing/report.md
      - Scorecard: results/crossing/reproduction.md
      - "Report, state variant": results/crossing/state-variant/report.md
      - "Scorecard, state variant": results/crossing/state-variant/reproduction.md
    - "PushT, 200 epochs":
      - Summary: results/pusht.md
      - Report: results/pusht/report.md
      - Scorecard: results/pusht/reproduction.md
    - "PushT, fixed source scale":
      - Summary: results/pusht-iso.md
      - Report: results/pusht-iso/report.md
    - "PushT, training length":
      - Summary: results/pusht-length.md
      - Report: results/pusht-length/report.md
      - Scorecard: results/pusht-length/reproduction.md
  - Benchmarks: benchmarks.md
  - CLI reference: reference/cli.md
  - Development: development.md
