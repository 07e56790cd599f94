# Documentation site of kncontrol. Build from the repository root:
#
#     pip install -e ".[docs]"
#     mkdocs build --strict
#
# `strict` turns every warning into an error: a page missing from the nav, a
# broken link or anchor, a missing snippet file or a docstring the API
# reference cannot render all fail the build (tests/test_docs.py runs it).
site_name: kncontrol
site_description: >-
  Data-driven controller synthesis with the Koopman–Nemytskii operator, built on CasADi.
docs_dir: docs
strict: true

theme:
  name: material
  font: false            # no web fonts from Google: the site renders offline
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - content.code.copy
    - search.suggest
    - search.highlight
  palette:
    - scheme: default
      primary: indigo
      accent: teal

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - footnotes
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  # Formulas: arithmatex marks them (generic mode: \(...\) and \[...\] in
  # span/div.arithmatex) and the hook below turns them into MathML at build
  # time, so pages render their equations without JavaScript or a network.
  - pymdownx.arithmatex:
      generic: true
  # Tutorial scripts, their recorded output and the generated comparison table
  # are included verbatim. Paths are relative to the repository root, which
  # is where `mkdocs build` runs; a missing file is an error.
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

# TeX -> MathML (latex2mathml) for the Markdown pages, the docstrings' :math:
# roles and the table of contents; a formula it cannot convert stops the build.
hooks:
  - docs/hooks/tex_mathml.py
extra_css:
  - stylesheets/mathml.css

# The hook's source is not part of the site.
exclude_docs: |
  /hooks/

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: numpy
            docstring_section_style: table
            show_root_heading: true
            show_root_full_path: false
            show_source: false
            show_signature_annotations: false
            separate_signature: true
            merge_init_into_class: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2

# Every page must be in the nav; links and anchors must resolve.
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

# Included by docs/studies/compare.md through snippets, not a page of its own.
not_in_nav: |
  /studies/compare_table.md
  /trust_table.md
  /studies/blas_spread.md
  /studies/suite_table.md

nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Concepts:
      - The Koopman–Nemytskii operator: concepts/kn-operator.md
      - Kernels: concepts/kernels.md
      - Kernel EDMD: concepts/kernel-edmd.md
      - Operator recursion and re-lifting: concepts/recursion.md
      - Policy evaluation: concepts/policy-evaluation.md
      - Kernel sum-of-squares optimisation: concepts/kernel-sos.md
  - Tutorials:
      - Your own plant and policy family: tutorials/custom-plant.md
      - Export to C and CasADi: tutorials/export-c.md
      - Benchmark your own plant: tutorials/benchmark-your-plant.md
  - Reproducing the paper:
      - Overview: studies/index.md
      - Liquid storage tank (§4.3): studies/tank.md
      - CSTR synthesis (§5.3): studies/cstr-synthesis.md
      - Comparison table (Table 1): studies/compare.md
      - Benchmark suite: studies/suite.md
      - Sample efficiency of the peers: studies/sample_efficiency.md
      - NMPC against LQR: nmpc_vs_lqr.md
      - Koopman MPC: koopman_mpc.md
      - Landau–Stuart motivation (§1.1–1.2): studies/landau-stuart.md
  - When to trust a synthesized law: trust.md
  - Choosing a controller: choosing.md
  - Architecture: architecture.md
  - Performance: performance.md
  - Command-line reference: cli.md
  - Conventions: conventions.md
  - Mutation testing: mutation.md
  - API reference:
      - Overview: api/index.md
      - Plants: api/plant.md
      - Policy families: api/policy.md
      - Snapshots: api/snapshots.md
      - Koopman–Nemytskii operator: api/operators.md
      - Costs: api/cost.md
      - Kernels: api/kernels.md
      - Synthesis: api/synthesis.md
      - Explicit controllers: api/controller.md
      - Kernel sum-of-squares: api/optimize.md
      - Controllers: api/baselines.md
      - Protocols: api/protocols.md
      - Diagnostics: api/diagnostics.md
      - Comparison: api/compare.md
      - Errors and warnings: api/errors.md
