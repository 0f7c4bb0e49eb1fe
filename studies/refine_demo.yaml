# Multi-fidelity refine, shown on one moisture content (18.7 %): the search
# runs on the smoke box (box scaled by 0.25, about 260 spheres, ~1 s per run),
# then three refine trials run on the quick box (0.35, about 740 spheres,
# ~4 s per run) and correct the smoke result by output space mapping
# (calib/refine.py). benchmarks/box_size.txt measures tau_max on the smoke box
# 17-38 % above the quick box's at equal parameters, so the smoke best misses
# the lab on the quick box by about that much; refine trial 0 shows it (the
# "before" error) and the best refine trial is the corrected answer.
# `calib export studies/refine_demo.yaml --format yaml` prints both
# (refine_before_error_pct, objective) beside the smoke error (search_error_pct).
name: refine_demo
description: Hulled millet at 18.7 % moisture, 10 trials on the smoke box, then 3 refine trials on the quick box.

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

# The range where the quick study's good trials sit at every moisture
# (sigma_coh ~ 5-50 kPa, eta ~ 0.03-0.1), widened by a factor of about
# three on each side: bonds much weaker than 2 kPa leave the envelope's
# intercept at zero, much stronger than 2e5 Pa lift tau at the lowest load
# far above the lab's 12.6 kPa; eta above 0.2 steepens it past the lab's
# friction angle.
parameters:
  cohesion_pa: {low: 2.0e3, high: 2.0e5, scale: log}
  eta: {low: 0.0, high: 0.2, scale: linear}

objective: mean

optimizer:
  initial_points: 5
  budget: 10
  acquisition: gp_hedge
  seed: 0
  batch_size: 2             # two candidates at a time for the two workers
  refine:
    fidelity: quick         # box_scale 0.35 > smoke's 0.25
    trials: 3

backend:
  name: dem
  fidelity: smoke
  timestep: fidelity        # mass scaling allows a larger step than Table 1's
  timeout_s: 600
  seed: 0
  threads: 1

executor:
  kind: local
  workers: 2
