site_name: phadapt
site_description: Adaptive tracking control of port-Hamiltonian mechanical systems, in JAX
strict: true
site_dir: build/site # ignored by git

theme:
  name: material
  font: false # no Google Fonts: the site builds and reads offline
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow
  palette:
    - scheme: default
      primary: blue grey

# Drafts for the lead (not published) and the build's own Python files.
exclude_docs: |
  _*.md
  *.py

# docs/_hooks.py: the command-line page is generated from phadapt.cli.build_parser(); the
# notebooks of notebooks/ become the Examples pages, rendered from their committed full-size
# executed copies in docs/examples/ (python docs/_notebooks.py refreshes the stale ones);
# MathJax is served from the site, and a page that loads an asset from another host fails.
hooks:
  - docs/_hooks.py

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences

plugins:
  - search
  - autorefs
  - mkdocs-jupyter:
      include: ["*.ipynb"]
      execute: false # docs/examples/*.ipynb are executed copies (python docs/_notebooks.py)
      include_source: true
      cache: false
      # The hook copies MathJax 2 (jupyter-server-mathjax) to assets/mathjax/ and writes
      # local/phadapt (its fonts); the notebook pages are examples/NAME/, two levels down.
      custom_mathjax_url: "../../assets/mathjax/MathJax.js?config=TeX-AMS-MML_HTMLorMML-full,Safe,local/phadapt"
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: null # the docstrings are markdown ("**Main arguments:**" ...)
            show_root_heading: true
            show_root_full_path: true
            show_root_members_full_path: false
            show_signature: true
            separate_signature: true
            show_signature_annotations: false
            show_source: false
            show_bases: false
            members_order: source
            filters: ["!^_"]
            heading_level: 3
            merge_init_into_class: true
            show_if_no_docstring: false

nav:
  - Getting started: index.md
  - The method: method.md
  - Guide:
      - Systems: systems.md
      - Controllers: controllers.md
      - Simulation and solver options: simulation.md
      - Before the robot: before_the_robot.md
      - "A real arm: the Panda": robots.md
      - Monte Carlo: monte_carlo.md
      - Tuning: tuning.md
      - Comparison: comparison.md
      - Command line: cli.md
      - Benchmarks: benchmarks.md
      - FAQ: faq.md
      - For developers: developers.md
  # Filled by docs/_hooks.py with every notebooks/*.ipynb, in file-name order.
  - Examples: []
  - API reference:
      - Overview: api/index.md
      - Systems: api/systems.md
      - Robots (phadapt.robots): api/robots.md
      - Controllers: api/controllers.md
      - Simulation: api/simulation.md
      - Monte Carlo and comparison: api/batch.md
      - Excitation: api/analysis.md
      - Tuning: api/tuning.md
      - Figures (phadapt.plot): api/plot.md
      - The paper (phadapt.paper): api/paper.md
      - Command line (phadapt.cli): api/cli.md
