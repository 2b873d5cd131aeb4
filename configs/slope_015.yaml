# Slope ascent at 0.15: one of the three walks of Kim, Wang, Rahmatalla, Swan, Arora,
# Abdel-Malek and Assouline, "Dynamic Motion Planning of 3D Human Locomotion Using
# Gradient-Based Optimization", ASME J. Biomech. Eng. 130 (2008),
# DOI 10.1115/1.2898730; Sec. 4.2 "Slope Ascending" (Table 3, second row:
# cost 2.16e-3, 87 major iterations).
#
# Sec. 4.2 keeps every parameter of the level walk (Sec. 4.1, configs/level.yaml)
# except gravity, which is rotated in the sagittal plane by the incline angle a
# (Eq. 42, ground frame x along the slope, z normal to it):
#   g = -9.81 (sin a e_x + cos a e_z) m/s^2.
# "Slope 0.15" is read as rise over run, a = atan(0.15) = 8.53 deg (the paper does
# not say; slope_unit: radians reads it as an angle).
#
# Everything else, as in the level walk:
#   three steps, LDS-LSS-RDS-RSS-LDS-LSS-RDS        plan.n_steps 3, plan.first_stance L
#   left toe LT1 from (-0.5, 0, 0) m to (0.5, 0, 0) m (along the slope)
#                                                    plan.start_toe / plan.end_toe
#   minimum stage duration 0.1 s                     gait.d_min
#   yaw moment bound Y_max = 0.01 N m (Sec. 3.2.7)   gait.y_max
#   friction coefficient mu = 0.45 (Sec. 3.2.8)      surface.friction
#   cost: trunk deviation from the gravity direction (UTP, Eq. 27)   cost.utp 1
# Static start and end (zero joint velocity and acceleration, Eq. 32) and the DE,
# JAL, FCA, ZYM and FFL constraints are always imposed.
#
# One deliberate difference: the paper uses one spline segment per stage with six
# samples; here each stage has six segments of one sample (the same six samples per
# stage), because one cubic segment per stage cannot keep a stance foot still: with
# six, the kinematic constraints alone are met to 1e-5 m, with three of two samples
# they stall at 5 mm. Set segments_per_stage: 1 and samples_per_segment: 6 for the
# paper's discretisation.

name: slope_015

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
  slope: 0.15                 # rise over run: atan(0.15) = 8.53 deg, uphill in +x
  slope_unit: rise_over_run
  friction: 0.45              # mu

gait:
  d_min: 0.1                  # minimum duration of every stage [s]
  y_max: 0.01                 # |yaw moment about the ZMP| bound [N m]

cost:
  utp: 1.0                    # upright trunk posture, the paper's only cost
  joint_acceleration: 0.0
  total_time: 0.0

discretization:
  segments_per_stage: 6       # the paper: 1
  samples_per_segment: 1      # the paper: 6 (so 6 samples per stage either way)
