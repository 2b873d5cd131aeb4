# A dataset of 6 slopes x 5 statures x 7 body masses = 210 variants of the paper's
# three-step walk (Kim et al. 2008, Sec. 4; configs/level.yaml explains every setting):
#
#   torchgait dataset configs/dataset_slopes_anthropometry.yaml --out runs/dataset_slopes_anthropometry
#   python scripts/plot_dataset.py runs/dataset_slopes_anthropometry
#
# The budgets below are a QUICK PASS (3.5 minutes for all 210 on one CPU thread): a
# coarse spline (2 segments per stage) and a few solver iterations, so no variant ends
# converged; the dataset records each variant's status. For walks that reach the
# constraints' tolerances, raise discretization.segments_per_stage to 6 and the solver
# budgets to the defaults (max_iter 300, max_evals 600, max_outer 30, max_inner 20):
# hours per batch on a CPU, which is what `--backend ray` on a cluster is for.

name: dataset_slopes_anthropometry

model:
  file: models/kim2008.yaml   # stature scales lengths by stature / 1.75 m, body mass the masses

plan:
  n_steps: 3                  # LDS LSS RDS RSS LDS LSS RDS
  first_stance: L
  start_toe: [-0.5, 0.0, 0.0] # LT1 at the start [m]
  end_toe: [0.5, 0.0, 0.0]    # LT1 at the end [m]

surface:
  slope_unit: rise_over_run
  friction: 0.45

gait:
  d_min: 0.1                  # s
  y_max: 0.01                 # N m

cost:
  utp: 1.0

discretization:
  segments_per_stage: 2       # quick pass (default 6)
  samples_per_segment: 1

solver:
  max_iter: 3                 # quick pass (default 300)
  max_evals: 6                # quick pass (default 600)
  max_outer: 2                # quick pass (default 30)
  max_inner: 3                # quick pass (default 20)

run:
  batch_size: 30              # variants per batched solve and per shard

dataset:
  backend: local              # or ray (--backend ray): see README, Datasets
  keep_shards: false

sweep:
  slope: [-0.10, -0.05, 0.0, 0.05, 0.10, 0.15]     # rise over run; negative = downhill
  stature: [1.55, 1.65, 1.75, 1.85, 1.95]          # m
  body_mass: [55, 65, 75, 85, 95, 105, 115]        # kg
