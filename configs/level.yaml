# Level walk: the first of the three walks of Kim, Wang, Rahmatalla, Swan, Arora,
# Abdel-Malek and Assouline, "Dynamic Motion Planning of 3D Human Locomotion Using
# Gradient-Based Optimization", ASME J. Biomech. Eng. 130 (2008),
# DOI 10.1115/1.2898730; Sec. 4.1 "Walking on a Level Plane" (Table 3, first row:
# cost 3.80e-4, 58 major iterations; Fig. 11: total time 4.65 s, every double
# support at the 0.1 s bound).
#
# What the paper fixes, and where it goes here:
#   three steps, LDS-LSS-RDS-RSS-LDS-LSS-RDS        plan.n_steps 3, plan.first_stance L
#   left toe LT1 at x_init = (-0.5, 0, 0) m and     plan.start_toe / plan.end_toe
#   x_final = (0.5, 0, 0) m: a one-metre walk
#   minimum stage duration 0.1 s                     gait.d_min
#   yaw moment bound Y_max = 0.01 N m (Sec. 3.2.7)   gait.y_max
#   friction coefficient mu = 0.45 (Sec. 3.2.8)      surface.friction
#   cost: trunk deviation from upright (UTP, Eq. 27) cost.utp 1, nothing else
#   level ground, gravity 9.81 m/s^2                 surface.slope 0
# Static start and end (zero joint velocity and acceleration, Eq. 32) and the DE,
# JAL, FCA, ZYM and FFL constraints are always imposed.
#
# One deliberate difference: the paper uses one spline segment per stage with six
# samples; here each stage has six segments of one sample (the same six samples per
# stage), because one cubic segment per stage cannot keep a stance foot still: with
# six, the kinematic constraints alone are met to 1e-5 m, with three of two samples
# they stall at 5 mm. Set segments_per_stage: 1 and samples_per_segment: 6 for the
# paper's discretisation.

name: level

model:
  file: models/kim2008.yaml   # the paper's 31-DOF, 82.8 kg model (configs/models/)
  anthropometry:
    stature: null             # null: the model's own (reference 1.75 m)
    body_mass: null           # null: the model's own 82.8 kg

plan:
  n_steps: 3                  # LDS-LSS-RDS-RSS-LDS-LSS-RDS: seven stages
  first_stance: L
  start_toe: [-0.5, 0.0, 0.0] # LT1 at the start [m], ground frame
  end_toe: [0.5, 0.0, 0.0]    # LT1 at the end [m]

surface:
  slope: 0.0                  # level
  slope_unit: rise_over_run
  friction: 0.45              # mu

gait:
  d_min: 0.1                  # minimum duration of every stage [s]
  y_max: 0.01                 # |yaw moment about the ZMP| bound [N m]

cost:
  utp: 1.0                    # upright trunk posture, the paper's only cost
  joint_acceleration: 0.0
  total_time: 0.0
  utp_top: spine3             # upper end of Eq. 27's trunk line: spine3 (the paper's x_sp3)
                              # or shoulders (the top of the thorax, so any lean costs)

discretization:
  segments_per_stage: 6       # the paper: 1
  samples_per_segment: 1      # the paper: 6 (so 6 samples per stage either way)
  yaw_rows: split             # |yaw moment| <= y_max as two rows per sample, linear in the
                              # moment (abs: one row |Y_D| - y_max, kinked at 0)
