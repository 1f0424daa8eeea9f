# The documentation site: `pip install -e '.[docs]' && mkdocs serve` (or `mkdocs build --strict`, as CI does).
# The pages are docs/*.md; docs/index.md is the README (python -m ffbench.doctables docs writes it).
site_name: ffbench
site_description: A MuJoCo physics testbench for feedforward motion control
docs_dir: docs
theme:
  name: mkdocs
markdown_extensions:
  - toc:
      permalink: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Scenario files: scenarios.md
  - Setpoints, feedforward, disturbances: motion.md
  - Physics and convergence: physics.md
  - Plants and robots: plants.md
  - Your own code: your-code.md
  - Frequency domain: frequency.md
  - Learning and tuning: tuning.md
  - Your machine (fit): fit.md
  - Sweeps and error budgets: sweeps.md
  - Results: outputs.md
  - Command line: cli.md
  - Troubleshooting: troubleshooting.md
  - Shipped scenarios: shipped.md
  - Speed and memory: speed.md
  - Layout, tests, sources: internals.md
