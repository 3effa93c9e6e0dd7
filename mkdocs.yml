# The documentation site: `make docs` (mkdocs build --strict into site/), or
# `.venv/bin/mkdocs serve -a 127.0.0.1:8001` for a live preview. The `docs` extra installs
# MkDocs and the Material theme. tests/test_docs.py builds it strictly too.
site_name: hybrid_agent
site_description: >-
  Hierarchical RL agents: a DQN executor acting every step, a pluggable planner (rules or an
  OpenAI-compatible LLM) consulted every N steps, a FastAPI service, training jobs.
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  gen_settings.py

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
    - toc.follow
extra_css:
  - stylesheets/extra.css

# Strict mode fails the build on every warning; these make the checks below warnings too
# (MkDocs 1.6 only logs some of them at INFO by default).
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
  - pymdownx.highlight
  - pymdownx.superfences

nav:
  - Home: index.md
  - Use it:
      - HTTP API: api.md
      - Planner and strategies: planner.md
      - Training and jobs: training.md
      - Failure analysis: analysis.md
      - Web console: console.md
  - Run it:
      - Deployment: deployment.md
      - LLM servers: llm-servers.md
      - Settings: settings.md
  - Measure it:
      - Benchmarks: benchmarks.md
  - Inside:
      - Architecture: ARCHITECTURE.md
      - Development: development.md
