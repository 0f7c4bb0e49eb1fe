# The README's main job: the paper's data, all six moisture contents, at the
# "quick" fidelity (box scaled by 0.33, about 800 spheres, 5 mm/s, 3 mm of
# shear, inertia mass-scaled by 100) and a small budget. It shows the whole
# service working end to end; its parameters are not the paper's accuracy.
name: quick
description: Hulled millet, six moisture contents, quick fidelity, 10 trials per moisture content.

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

parameters:
  cohesion_pa: {low: 1.0e3, high: 1.0e6, scale: log}
  eta: {low: 0.0, high: 0.3, scale: linear}

objective: mean

optimizer:
  initial_points: 5
  budget: 10
  acquisition: gp_hedge
  seed: 0
  batch_size: 2             # two candidates at a time for the two workers

backend:
  name: dem
  fidelity: quick
  timestep: fidelity        # mass scaling allows a larger step than Table 1's
  timeout_s: 600
  seed: 0
  threads: 1

executor:
  kind: local
  workers: 2
