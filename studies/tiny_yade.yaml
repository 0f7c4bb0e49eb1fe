# The smallest calibration that runs on real Yade (2023.02a, `apt-get install
# -y yade`): one moisture content (18.7 %), two trials, a box scaled by 0.17
# (about 120 spheres), 0.6 mm of shear. It checks that the Yade backend takes
# part in a calibration end to end; its numbers say nothing about the paper.
name: tiny_yade
description: Hulled millet at 18.7 % moisture, two trials on the Yade backend, a tiny box.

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

apparatus:
  length_mm: 60
  width_mm: 60
  lower_height_mm: 15
  upper_height_mm: 15
  damping: 0.5

lab:
  materials: data/hulled_millet_materials.csv
  shear_strength: data/hulled_millet_shear_strength.csv
  moisture_pct: [18.7]

parameters:
  cohesion_pa: {low: 1.0e3, high: 1.0e5, scale: log}
  eta: {low: 0.0, high: 0.2, scale: linear}

objective: mean

optimizer:
  initial_points: 2
  budget: 2
  acquisition: gp_hedge
  seed: 0
  batch_size: 2

backend:
  name: yade
  fidelity:
    preset: smoke
    box_scale: 0.17
    shear_distance_mm: 0.6
    sample_interval_mm: 0.05
    deposit_max_steps: 1000000
  timestep: fidelity        # mass scaling allows a larger step than Table 1's
  timeout_s: 300
  seed: 0
  threads: 1

executor:
  kind: local
  workers: 2
