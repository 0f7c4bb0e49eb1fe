# Multi-fidelity refine from the quick box to the 0.5 box, on one moisture
# content (18.7 %): the search runs as the README's main job does (quick box,
# two replicate samples, deposited to 1e-2, 8 trials), then three refine
# trials run on a box scaled by 0.5 (30 x 30 x 15 mm, about 2 200 spheres) at
# the quick physics (its shear speed, mass scaling and time step), on two
# samples of that box, and correct the quick result by output space mapping
# (calib/refine.py). benchmarks/box_size.txt measures tau_max per sigma on
# the quick box 10 +- 5 % above the 0.5 box's at equal parameters.
# `calib validate` then runs the calibrated (refine) trial on three fresh
# samples of the 0.5 box, and `calib export` prints the search's error, the
# "before" error (the search's best on the 0.5 box) and the calibrated one.
name: refine_medium
description: Hulled millet at 18.7 % moisture, 8 trials on the quick box, then 3 refine trials on a 0.5 box at the quick physics.

material:
  diameter_mm: 1.8
  diameter_std_mm: 0.1
  young_pa: 20.0e6
  stiffness_ratio: 0.2
  alpha_kr: 2.0
  alpha_ktw: 2.0

wall:
  density_kg_m3: 7750
  young_pa: 200.0e9
  stiffness_ratio: 0.3
  friction_deg: 40.1

apparatus:                  # shear speed and distance: each fidelity's own
  length_mm: 60
  width_mm: 60
  lower_height_mm: 15
  upper_height_mm: 15
  damping: 0.5

lab:
  materials: data/hulled_millet_materials.csv
  shear_strength: data/hulled_millet_shear_strength.csv
  moisture_pct: 18.7

# The main job's range, reasoned in studies/quick.yaml.
parameters:
  cohesion_pa: {low: 2.0e3, high: 2.0e5, scale: log}
  eta: {low: 0.0, high: 0.15, scale: linear}

objective: mean

optimizer:
  initial_points: 4
  budget: 8
  acquisition: gp_hedge
  seed: 0
  batch_size: 2             # two candidates at a time for the two workers
  refine:
    # the 0.5 box at the quick physics (box_scale 0.5 > quick's 0.35)
    fidelity: {preset: quick, box_scale: 0.5, deposit_unbalanced: 1.0e-2}
    trials: 3

backend:
  name: dem
  fidelity: {preset: quick, deposit_unbalanced: 1.0e-2}
  replicates: 2             # two samples per fidelity; a trial is scored on the mean over both
  timestep: fidelity        # mass scaling allows a larger step than Table 1's
  timeout_s: 1800            # a 0.5-box deposition takes minutes
  seed: 0
  threads: 1

executor:
  kind: local
  workers: 2

validation:
  samples: 3                # `calib validate`: three fresh samples of the 0.5 box
