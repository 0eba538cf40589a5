# The documentation site: `pip install -e ".[docs]" && mkdocs build --strict` (README.md, "Documentation").
# CI (.ci/run) builds it with --strict, so a warning (a broken link or image, a page include
# or a command's help that fails) fails the build.
site_name: uges
site_description: Offline robot RL from cheap agent data and a few human demonstrations, with UGES
docs_dir: docs
site_dir: site
theme:
  name: readthedocs
  navigation_depth: 3
# docs/hooks/uges_docs.py: the CLI reference generated from the typer app, and the pages that
# include README.md and recipes/README.md (one text for the site and for GitHub).
hooks:
  - docs/hooks/uges_docs.py
exclude_docs: |
  hooks/
watch:
  - README.md
  - recipes/README.md
  - uges_cli/cli
markdown_extensions:
  - toc:
      permalink: true
  - tables
validation:
  # Report links to missing pages or images and to missing anchors; --strict turns both into errors.
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - A tour of the commands: tour.md
  - UGES, as implemented: uges.md
  - Results:
      - Monolith, state observations: results/monolith.md
      - Monolith, depth images: results/monolith-depth.md
      - MuJoCo at CPU scale: results/mujoco-cpu.md
      - Every report kept: results/README.md
      - The regime sweep: results/monolith-regime/README.md
      - HalfCheetah's regime sweep: results/halfcheetah-regime/README.md
      - Ant's regime sweep: results/ant-regime/README.md
      - Ant, warm-start sweep, every run group: results/ant-regime-warmstart/regime.md
      - Ant, 30,000 steps, every run group: results/ant-regime-long/regime.md
  - Recipes: recipes.md
  - Parallel runs and Ray clusters: cluster.md
  - Speed: speed.md
  - The run directory: run-directory.md
  - Datasets: datasets.md
  - Environments: environments.md
  - Training with d3rlpy: d3rlpy.md
  - LeRobot datasets: lerobot.md
  - CLI reference: cli.md
  - Architecture: architecture.md
  - Development: development.md
