site_name: rl4eng
site_description: Reinforcement learning on engineering control problems, against PID, rules, MPC and the exact optimum.
docs_dir: docs
strict: true
# Every broken link or anchor is a warning, and --strict makes it an error.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

markdown_extensions:
  - admonition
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
            # Types are read from the signatures; a few internal parameters have none, and their
            # docstrings say in words what they are.
            docstring_options:
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: false
            separate_signature: true

nav:
  - Home: index.md
  - Guide:
      - Installing and running: guide/running.md
      - How a run works: guide/architecture.md
      - The plants: guide/plants.md
      - Configuration: guide/configuration.md
      - Sweeps and the report: guide/sweeps.md
      - Interrupting and resuming: guide/resume.md
      - Reliability: guide/reliability.md
      - Gymnasium and SB3: guide/gymnasium.md
      - Extending: guide/extending.md
      - Your plant in one file: guide/your-plant.md
  - Results:
      - Quality: results/quality.md
      - Real markets: results/markets.md
      - Changing conditions: results/conditions.md
      - Speed: results/speed.md
      - Stable-Baselines3: results/sb3.md
  - Experiments:
      - Tuning history (2026-12): experiments/2026-12-tuning.md
      - Performance (2026-12): experiments/2026-12-performance.md
      - The market battery's DQN (2026-12): experiments/2026-12-battery-market.md
  - API reference:
      - api/index.md
      - Plants: api/plants.md
      - The chapter's plants: api/chapter_plants.md
      - Derived plants: api/derived_plants.md
      - Agents: api/agents.md
      - Policies: api/policy.md
      - Control library: api/control.md
      - Evaluation: api/evaluate.md
      - Report and statistics: api/report.md
      - Training: api/train.md
      - Benchmarks: api/bench.md
