# The project's documentation site: `pip install -e ".[docs]"`, then `mkdocs serve` (http://127.0.0.1:8000)
# or `mkdocs build --strict` (into site/, git-ignored; .ci/run builds it, so a dead link fails CI).
site_name: twotank-lab
site_description: Lab software for the state-coupled two-tank rig, simulated or real, as agents on Zenoh, recorded to Rerun.
docs_dir: docs
site_dir: site
# mkdocs's built-in theme: no theme package to install or keep up with.
theme:
  name: mkdocs
  navigation_depth: 3
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
# Everything a reader could trip on is a warning, so that --strict fails on it: a link to a page or
# a file that is not there, a link to a heading that is not there, a page left out of the nav.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Start: index.md
  - How the lab works: how-it-works.md
  - Commands and scenarios: reference.md
  - Guides:
      - Writing an agent: agents.md
      - Recordings and viewing: viewing.md
      - The rig: rig.md
      - Firmware in the loop: firmware-in-the-loop.md
      - Identification: identification.md
      - Predict, then run: predict.md
      - The lab network: lab-network.md
      - The lab service: lab-service.md
      - Control laws: laws.md
      - Write your first law: first-law.md
      - Sweeps and tuning: sweeps.md
      - The result of a run: result-type.md
  - Results, next to the paper's: results.md
  - Performance: performance.md
  - Where things are: layout.md
