# Multi-fidelity refine onto the paper's box (box_scale 1.0, 60 x 60 x 30 mm, about
# 19 000 spheres), on one moisture content (18.7 %): the search runs at the main
# job's fidelity (studies/quick.yaml: quick box, mass scaling x400, shear step 0.8 x
# Eq. 23, deposited to 1e-2), on two replicate samples of its own, 6 trials
# through the tau surrogate; then three refine trials run on two samples of the
# 1.0 box at the same physics, and correct the quick result by output space
# mapping (calib/refine.py). benchmarks/box_size-main.txt measures tau_max/sigma
# on the quick box 1.15 +- 0.09 x the 1.0 box's at equal parameters (18.7 %,
# 10 kPa, eta 0.05). A 1.0-box sample takes 45-63 min of CPU to deposit; the
# two used here are seeds 3 and 4 of that ladder (the same deposition tests), kept
# by content in backend.options.cache_dir, so a run that finds them there shears only.
# Results: benchmarks/refine_large.txt.
name: refine_large
description: Hulled millet at 18.7 % moisture, 6 trials at the main job's fidelity, then 3 refine trials on the paper's 60 mm box at the same physics.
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

apparatus:                  # shear speed and distance: the fidelity's
  length_mm: 60
  width_mm: 60
  lower_height_mm: 15
  upper_height_mm: 15
  damping: 0.5

lab:
  materials: data/hulled_millet_materials.csv
  shear_strength: data/hulled_millet_shear_strength.csv
  moisture_pct: 18.7

# The searched range, reasoned from the lab loads rather than taken wide:
# - a bond holds F = sigma_coh * pi * r^2 (Eq. 10, r = 0.9 mm: 2.5e-6 m^2);
#   a contact in the shear zone carries about sigma_n * d^2 = 0.04-0.1 N at
#   the lab's 12-29 kPa. Below ~2 kPa a bond holds under a tenth of that and
#   cannot change tau_max measurably; above ~200 kPa it holds ten times the
#   largest contact force, bonds stop breaking and tau_max runs far above the
#   lab (the lab envelopes' intercepts are only 3-6 kPa).
# - eta is the rolling lever arm over the radius: near zero for a sphere, of
#   the order of the asphericity for a round grain; hulled millet is nearly
#   round (the paper finds 0.05 at every moisture), so 0-0.15.
parameters:
  cohesion_pa: {low: 2.0e3, high: 2.0e5, scale: log}
  eta: {low: 0.0, high: 0.15, scale: linear}

objective: mean

optimizer:
  initial_points: 3
  budget: 6
  acquisition: gp_hedge
  seed: 0
  batch_size: 2
  surrogate: tau
  refine:
    # the paper's box at the main job's physics: only box_scale differs from backend.fidelity
    fidelity: {preset: quick, deposit_unbalanced: 1.0e-2, mass_scale: 400, timestep_factor: 0.8, deposit_timestep_factor: 0.5, box_scale: 1.0}
    trials: 3

backend:
  name: dem
  # the main job's fidelity (its choices reasoned and measured in studies/quick.yaml)
  fidelity: {preset: quick, deposit_unbalanced: 1.0e-2, mass_scale: 400, timestep_factor: 0.8, deposit_timestep_factor: 0.5}
  replicates: 2             # two samples of each box, seeds 3 and 4, deposited with this moisture's material
  seed: 3
  timestep: fidelity
  timeout_s: 5400           # a 1.0-box deposition not in the cache takes about an hour
  threads: 1
  options:
    cache_dir: .calib-cache/packings   # deposited samples by content (relative to where calib runs)

executor:
  kind: local
  workers: 2

validation:
  samples: 3                # `calib validate`: three fresh samples of the 1.0 box (45-63 min of CPU each to deposit)
