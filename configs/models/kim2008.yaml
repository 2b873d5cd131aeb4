# The 31-DOF human of Kim et al. 2008 (J. Biomech. Eng. 130(3), 2008, doi:10.1115/1.2898730), as data.
#
# What the paper fixes: the lengths L0..L13 (cm), the mass table (82.8 kg), the
# coordinate order q0..q31 (q0-q2 pelvis rotations, q3-q27 joint rotations,
# q28-q30 pelvis translations; q7 the third spinal joint; q13/q14/q15 right hip
# extension / knee extension / ankle plantar flexion), six contact points per foot.
#
# What it leaves open (its Fig. 4 with the joint axes is missing) and how it is
# reconstructed here:
#  - Chain: q3-q7 spine (spine1: q3 flexion-extension, q4 lateral bending;
#    spine2: q5 flexion-extension, q6 axial rotation; spine3: q7 axial rotation),
#    q8-q10 right arm (shoulder flexion, shoulder abduction, elbow flexion),
#    q11-q17 right leg (hip abduction, hip internal rotation, hip extension, knee
#    extension, ankle plantar flexion, ankle inversion, toe extension), q18-q20
#    left arm, q21-q27 left leg in the same order. 3+5+3+7+3+7 = 28 rotations.
#    A toe joint per foot is implied by the mass table's "hind foot, toes" and
#    by Table 1's double-support rows, where the rear foot keeps its ball and toe
#    points down while the heel lifts.
#  - Length mapping (cm): L0, L1, L2 the three spinal links above the pelvis
#    centre (pelvis->spine1->spine2->spine3), L3 spine3 to shoulder level,
#    L4 half shoulder width, L5 upper arm, L6 forearm, L7 half hip width,
#    L8 pelvis centre above the hip joint centres, L9 thigh, L10 shank,
#    L11 ankle centre above the sole, L12 ankle to the ball (toe joint),
#    L13 ball to toe tip. The small L0..L2 fit short vertebral links; L7/L8 fit
#    hip joint centres 17 cm apart, 9 cm below the pelvis centre; L11..L13
#    are the only lengths left for the foot.
#  - Frames: each segment frame has x anterior, y left, z up in the neutral
#    posture (all angles zero: upright, arms hanging, feet flat and parallel).
#    Axes below are unit vectors in the parent frame of each DOF; signs are
#    chosen so that the anatomical name is the positive direction
#    (e.g. right hip abduction is a rotation about -x, left about +x).
#  - Masses: the paper's "trunk" 35 kg is split over the three links above the
#    pelvis in de Leva (1996) proportions (abdomen 16.33 %, thorax + head
#    22.90 % of body mass): lumbar 7.285, abdomen 7.285, thorax 20.43 kg. The
#    paper's "hind foot, toes" 1.16 kg is split 1.00 (foot) + 0.16 (toes).
#    Group sums reproduce the paper's table exactly (see `group`).
#  - Segment COM fractions along the segment from the proximal joint follow
#    de Leva (1996, J. Biomech. 29:1223), male: upper arm 0.5772, thigh 0.4095,
#    shank 0.4459; forearm + hand 0.682 of the forearm length (Dempster 1955).
#  - Foot geometry (derived, not in the paper): heel contact 0.5*L11 behind the
#    ankle; the foot is a rectangle 8 cm wide. It has to be: Table 2 bounds the
#    single-support BOS by the heel and toe corners alone, so the ball points must
#    not stick out of the heel-toe outline, and Eq. 29 tests the feet against their
#    medial ball-toe and heel-toe lines, which must be parallel to the foot's axis
#    for a long narrow step not to raise a false collision. The toe joint axis
#    lies on the sole under the ball, so the ball points B1/B2 stay on it and
#    the heel can lift while ball and toe stay down. Point 1 is medial, 2 lateral.
#  - Joint limits (healthy adult active range of motion): AAOS, "Joint Motion:
#    Method of Measuring and Recording" (1965) and Greene & Heckman, "The
#    Clinical Measurement of Joint Motion" (AAOS 1994) for the limbs; White &
#    Panjabi, "Clinical Biomechanics of the Spine" (2nd ed. 1990) for the spine,
#    whose regional ranges are split over the joints that share them. Two limits
#    are the weight-bearing ranges instead of the passive clinical ones, because
#    the paper's contact sets demand them: ankle dorsiflexion 30 deg (the
#    weight-bearing lunge range of healthy adults is 35-45 deg; the 20 deg
#    open-chain value makes a 0.5 m step infeasible when the rear foot must
#    stay flat until the front foot lands, as Table 1 requires) and knee
#    hyperextension 5 deg (AAOS lists 0-10 deg). Pelvis
#    rotations and translations get wide bounds (they are global coordinates).
#  - reference_stature is not given in the paper; 1.75 m is assumed (it only
#    sets what `stature` means when scaling).

name: kim2008
length_unit: cm
reference_stature: 1.75
lengths: {L0: 5.63, L1: 5.44, L2: 6.00, L3: 18.13, L4: 12.57, L5: 30.48, L6: 24.74,
          L7: 8.52, L8: 9.00, L9: 38.26, L10: 39.45, L11: 9.00, L12: 9.00, L13: 10.00}
# derived quantities, in length_unit, may use the lengths above
parameters: {heel: 0.5*L11, w_heel: 8.0, w_ball: 8.0, w_toe: 8.0}
# the paper's mass table (kg), per side for limbs; checked against the segments
mass_table: {trunk: 35.00, pelvis: 14.00, upper_arm: 2.24, forearm_hand: 1.78,
             thigh: 8.00, shank: 3.72, foot_toes: 1.16}

segments:
  - name: pelvis
    parent: null
    group: pelvis
    mass: 14.00
    com: [0, 0, -0.3*L8]
    joint:
      name: root
      offset: [0, 0, 0]
      dofs:   # translations first, then yaw, obliquity, tilt
        - {q: 28, name: pelvis_tx, type: prismatic, axis: [1, 0, 0], limits: [-10.0, 10.0]}
        - {q: 29, name: pelvis_ty, type: prismatic, axis: [0, 1, 0], limits: [-2.0, 2.0]}
        - {q: 30, name: pelvis_tz, type: prismatic, axis: [0, 0, 1], limits: [0.3, 1.5]}
        - {q: 0, name: pelvis_rotation, type: revolute, axis: [0, 0, 1], limits_deg: [-60, 60]}
        - {q: 1, name: pelvis_list, type: revolute, axis: [1, 0, 0], limits_deg: [-30, 30]}
        - {q: 2, name: pelvis_tilt, type: revolute, axis: [0, 1, 0], limits_deg: [-45, 45]}
  - name: lumbar
    parent: pelvis
    group: trunk
    mass: 7.285
    com: [0, 0, 0.5*L1]
    joint:
      name: spine1
      offset: [0, 0, L0]
      dofs:
        - {q: 3, name: spine1_flexion, type: revolute, axis: [0, 1, 0], limits_deg: [-15, 30]}
        - {q: 4, name: spine1_bending, type: revolute, axis: [1, 0, 0], limits_deg: [-15, 15]}
  - name: abdomen
    parent: lumbar
    group: trunk
    mass: 7.285
    com: [0, 0, 0.5*L2]
    joint:
      name: spine2
      offset: [0, 0, L1]
      dofs:
        - {q: 5, name: spine2_flexion, type: revolute, axis: [0, 1, 0], limits_deg: [-15, 30]}
        - {q: 6, name: spine2_rotation, type: revolute, axis: [0, 0, 1], limits_deg: [-15, 15]}
  - name: thorax
    parent: abdomen
    group: trunk
    mass: 20.43
    com: [0, 0, 0.75*L3]
    joint:
      name: spine3
      offset: [0, 0, L2]
      dofs:
        - {q: 7, name: spine3_rotation, type: revolute, axis: [0, 0, 1], limits_deg: [-25, 25]}
  - name: upperarm_r
    parent: thorax
    group: upper_arm
    mass: 2.24
    com: [0, 0, -0.5772*L5]
    joint:
      name: shoulder_r
      offset: [0, -L4, L3]
      dofs:
        - {q: 8, name: shoulder_flexion_r, type: revolute, axis: [0, -1, 0], limits_deg: [-60, 170]}
        - {q: 9, name: shoulder_abduction_r, type: revolute, axis: [-1, 0, 0], limits_deg: [-30, 170]}
  - name: forearm_r
    parent: upperarm_r
    group: forearm_hand
    mass: 1.78
    com: [0, 0, -0.682*L6]
    joint:
      name: elbow_r
      offset: [0, 0, -L5]
      dofs:
        - {q: 10, name: elbow_flexion_r, type: revolute, axis: [0, -1, 0], limits_deg: [0, 150]}
  - name: thigh_r
    parent: pelvis
    group: thigh
    mass: 8.00
    com: [0, 0, -0.4095*L9]
    joint:
      name: hip_r
      offset: [0, -L7, -L8]
      dofs:
        - {q: 11, name: hip_abduction_r, type: revolute, axis: [-1, 0, 0], limits_deg: [-30, 45]}
        - {q: 12, name: hip_rotation_r, type: revolute, axis: [0, 0, 1], limits_deg: [-45, 45]}
        - {q: 13, name: hip_extension_r, type: revolute, axis: [0, 1, 0], limits_deg: [-120, 30]}
  - name: shank_r
    parent: thigh_r
    group: shank
    mass: 3.72
    com: [0, 0, -0.4459*L10]
    joint:
      name: knee_r
      offset: [0, 0, -L9]
      dofs:
        - {q: 14, name: knee_extension_r, type: revolute, axis: [0, -1, 0], limits_deg: [-140, 5]}
  - name: foot_r
    parent: shank_r
    group: foot_toes
    mass: 1.00
    com: [0.4*L12, 0, -0.5*L11]
    joint:
      name: ankle_r
      offset: [0, 0, -L10]
      dofs:
        - {q: 15, name: ankle_plantarflexion_r, type: revolute, axis: [0, 1, 0], limits_deg: [-30, 50]}
        - {q: 16, name: ankle_inversion_r, type: revolute, axis: [1, 0, 0], limits_deg: [-15, 35]}
  - name: toes_r
    parent: foot_r
    group: foot_toes
    mass: 0.16
    com: [0.4*L13, 0, 0.1*L11]
    joint:
      name: toe_r
      offset: [L12, 0, -L11]
      dofs:
        - {q: 17, name: toe_extension_r, type: revolute, axis: [0, -1, 0], limits_deg: [-30, 70]}
  - name: upperarm_l
    parent: thorax
    group: upper_arm
    mass: 2.24
    com: [0, 0, -0.5772*L5]
    joint:
      name: shoulder_l
      offset: [0, L4, L3]
      dofs:
        - {q: 18, name: shoulder_flexion_l, type: revolute, axis: [0, -1, 0], limits_deg: [-60, 170]}
        - {q: 19, name: shoulder_abduction_l, type: revolute, axis: [1, 0, 0], limits_deg: [-30, 170]}
  - name: forearm_l
    parent: upperarm_l
    group: forearm_hand
    mass: 1.78
    com: [0, 0, -0.682*L6]
    joint:
      name: elbow_l
      offset: [0, 0, -L5]
      dofs:
        - {q: 20, name: elbow_flexion_l, type: revolute, axis: [0, -1, 0], limits_deg: [0, 150]}
  - name: thigh_l
    parent: pelvis
    group: thigh
    mass: 8.00
    com: [0, 0, -0.4095*L9]
    joint:
      name: hip_l
      offset: [0, L7, -L8]
      dofs:
        - {q: 21, name: hip_abduction_l, type: revolute, axis: [1, 0, 0], limits_deg: [-30, 45]}
        - {q: 22, name: hip_rotation_l, type: revolute, axis: [0, 0, -1], limits_deg: [-45, 45]}
        - {q: 23, name: hip_extension_l, type: revolute, axis: [0, 1, 0], limits_deg: [-120, 30]}
  - name: shank_l
    parent: thigh_l
    group: shank
    mass: 3.72
    com: [0, 0, -0.4459*L10]
    joint:
      name: knee_l
      offset: [0, 0, -L9]
      dofs:
        - {q: 24, name: knee_extension_l, type: revolute, axis: [0, -1, 0], limits_deg: [-140, 5]}
  - name: foot_l
    parent: shank_l
    group: foot_toes
    mass: 1.00
    com: [0.4*L12, 0, -0.5*L11]
    joint:
      name: ankle_l
      offset: [0, 0, -L10]
      dofs:
        - {q: 25, name: ankle_plantarflexion_l, type: revolute, axis: [0, 1, 0], limits_deg: [-30, 50]}
        - {q: 26, name: ankle_inversion_l, type: revolute, axis: [-1, 0, 0], limits_deg: [-15, 35]}
  - name: toes_l
    parent: foot_l
    group: foot_toes
    mass: 0.16
    com: [0.4*L13, 0, 0.1*L11]
    joint:
      name: toe_l
      offset: [L12, 0, -L11]
      dofs:
        - {q: 27, name: toe_extension_l, type: revolute, axis: [0, -1, 0], limits_deg: [-30, 70]}

# The 12 contact points, in the frame of the segment that carries them.
# Medial (1) is toward the body's midline: -y for the left foot, +y for the right.
foot_points:
  LH1: {segment: foot_l, position: [-heel, -0.5*w_heel, -L11]}
  LH2: {segment: foot_l, position: [-heel, 0.5*w_heel, -L11]}
  LB1: {segment: foot_l, position: [L12, -0.5*w_ball, -L11]}
  LB2: {segment: foot_l, position: [L12, 0.5*w_ball, -L11]}
  LT1: {segment: toes_l, position: [L13, -0.5*w_toe, 0]}
  LT2: {segment: toes_l, position: [L13, 0.5*w_toe, 0]}
  RH1: {segment: foot_r, position: [-heel, 0.5*w_heel, -L11]}
  RH2: {segment: foot_r, position: [-heel, -0.5*w_heel, -L11]}
  RB1: {segment: foot_r, position: [L12, 0.5*w_ball, -L11]}
  RB2: {segment: foot_r, position: [L12, -0.5*w_ball, -L11]}
  RT1: {segment: toes_r, position: [L13, 0.5*w_toe, 0]}
  RT2: {segment: toes_r, position: [L13, -0.5*w_toe, 0]}
