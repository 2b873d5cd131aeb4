# A grid of 4 slopes x 3 statures = 12 variants of the paper's walk (Kim et al. 2008,
# Sec. 4; configs/level.yaml explains every number below), solved as one batch.
#
# Each sweep axis is a key path (e.g. surface.slope) or a short alias; the variants
# are the Cartesian product, in the order written (the last axis varies fastest),
# named <name>__<axis><value>_..., e.g. sweep_slope_stature__slope0.15_stature1.7.
# A sweep may vary model.anthropometry, plan (not n_steps or first_stance),
# surface and gait: what the variants of one batched solve may differ in.

name: sweep_slope_stature

model:
  file: models/kim2008.yaml   # the paper's model; stature scales every length by
                              # stature / 1.75 m (its reference stature)

plan:
  n_steps: 3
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

sweep:
  slope: [0.0, 0.05, 0.10, 0.15]      # surface.slope, rise over run
  stature: [1.55, 1.70, 1.85]         # model.anthropometry.stature [m]
