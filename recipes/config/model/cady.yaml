# CADY: f^C (fully wired) -> Integrated Gradients -> p -> f^D = decoders(encoder(x) * mask), the mask per mask_mode.
defaults:
  - /schema/model/cady@_here_   # CADYModelConfig (recipes/config_schema.py)
  - _self_

name: cady
activation: silu     # the paper names none; PETS (mbrl-lib) uses SiLU
encoder: dense       # the paper's Linear(n+p, n+p); per_feature makes a masked edge exactly inert
contribution_encoder: null  # f^C's encoder; null: the same as f^D's (the paper's f^C is a copy of f^D)
mask_mode: expected  # how f^D draws its masks (fitting and planning): expected (p as soft gates: docs/recipes.md)
                     # | sample (the paper: M ~ Bernoulli(p) per call) | most_likely
                     # | full (all ones: f^D is then f^C's fully wired architecture, benchmarks/tasks.py's 'full')
hidden_sizes: null   # f^D's and f^C's decoder widths; null: the task's preset
contribution_hidden_sizes: null  # f^C's decoder widths; null: f^D's (the paper's f^C is a copy of f^D)
members: 1           # f^D's side-by-side members (the paper's single model); see member_propagation
member_propagation: moment  # how f^D's members predict: moment (their mixture) | tsinf (particle k keeps member
                     # k % members: with planner.particles=members and planner.particle_reduction=max the
                     # planner is optimistic over the members: docs/recipes.md)
contribution_members: 1  # the paper's single f^C; K > 1 fits K copies side by side, p from their mean (docs/recipes.md)
rho_min: 0.02        # the paper's clip bound of the edge probabilities
estimator: paper     # attributions -> p: paper (the paper's: relative to the output's strongest parent)
                     # | noise_floor (does the edge exist? calibrated against the model's noise)
                     # | shadow (does the edge exist, against shadow copies of the inputs that f^C also reads);
                     # how they compare: docs/structure_quality.md
ig_steps: 32         # Integrated-Gradients quadrature nodes (Gauss-Legendre)
ig_samples: 2000     # transitions attributed per estimate
ig_data: all         # which transitions are attributed: all (the buffer) | random (trial 0's random-action ones)
