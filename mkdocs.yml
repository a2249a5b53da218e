site_name: tdstar
site_description: Optimal control of nonholonomic mechanical systems by the indirect method, in JAX.
repo_url: https://github.com/tdstar/tdstar
edit_uri: ""
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest
  palette:
    - scheme: default
      primary: indigo

# The worked examples are run when the site is built (docs/hooks/examples.py):
# their tables and figures are those of the code as it is.
hooks:
  - docs/hooks/examples.py

markdown_extensions:
  - admonition
  - pymdownx.details
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
  - pymdownx.arithmatex:
      generic: true

extra_javascript:
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: false
            show_bases: false
            filters: ["!^_"]
            heading_level: 2

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - From mechanics to the Hamiltonian: mechanics.md
      - Flows and integrators: integrators.md
      - "From nothing: tdstar.direct": direct.md
      - Kinematic systems: kinematic.md
      - Free final time: free_time.md
      - Terminal costs: terminal_costs.md
      - Bounded controls: bounds.md
      - State constraints: constraints.md
      - Sweeps, continuation, sensitivities: sweeps.md
      - Through folds (arclength): arclength.md
      - Conjugate points: second_order.md
      - Feedback and closed loops: feedback.md
      - Saving and loading: saving.md
      - Errors and result codes: errors.md
      - Performance and caching: performance.md
  - Examples:
      - The paper's obstacle experiment: examples/chaplygin_obstacle.md
      - The CVT: examples/cvt.md
      - A 1000-point kappa sweep: examples/kappa_sweep.md
      - Two branches by arclength: examples/obstacle_branches.md
      - A torque bound: examples/obstacle_torque_bound.md
      - Around a hard disc: examples/hard_disc.md
      - Boundary arcs: examples/boundary_arc.md
      - Heisenberg geodesics: examples/heisenberg_geodesics.md
      - Parking a unicycle: examples/unicycle_parking.md
      - Feedback from perturbed starts: examples/sleigh_feedback.md
      - Receding horizon: examples/sleigh_receding_horizon.md
      - The sleigh in minimum time: examples/sleigh_min_time.md
      - A rolling disk: examples/rolling_disk.md
      - Long-time energy: examples/long_time_energy.md
      - The direct method converges: examples/direct_convergence.md
      - Gauss collocation on D: examples/direct_gauss.md
  - Coming from scipy or CasADi: coming-from.md
  - API reference:
      - Problems and Hamiltonians: api/problems.md
      - Boundary-value problems and solutions: api/bvp.md
      - Solving: api/solve.md
      - Integrators and flows: api/integrators.md
      - Sweeps: api/sweeps.md
      - Second order and sensitivities: api/analysis.md
      - Feedback and closed loops: api/control.md
      - Results and errors: api/results.md
  - The paper's errata: errata.md
  - Architecture: architecture.md
