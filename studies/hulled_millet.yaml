# The paper's study (reference: direct shear box tests of hulled millet):
# six moisture contents, three normal loads each, the paper's particle, wall
# and apparatus, full fidelity (60 x 60 x 30 mm box, about 21 000 spheres).
# Expensive: each trial is three full-size shear tests.
name: hulled-millet
description: >-
  Hulled millet, six moisture contents (11.2-28.2 %), normal loads 11.96, 19.61
  and 29.42 kPa; calibrate the bond strength (sigma_coh = tau_coh) and the
  rolling/twisting resistance (eta_r = eta_tw) per moisture content.

material:
  diameter_mm: 1.8          # sieve analysis
  diameter_std_mm: 0.1      # d = 1.8 +- 0.1 mm, normal distribution
  young_pa: 20.0e6          # E = 20 MPa (literature)
  stiffness_ratio: 0.2      # nu = ks/kn
  alpha_kr: 2.0             # Eq. 15
  alpha_ktw: 2.0            # Eq. 16

wall:                       # steel
  density_kg_m3: 7750
  young_pa: 200.0e9
  stiffness_ratio: 0.3
  friction_deg: 40.1

apparatus:
  length_mm: 60
  width_mm: 60
  lower_height_mm: 15
  upper_height_mm: 15
  shear_speed_mm_s: 1.0     # the simulations' speed (the lab sheared at 0.02 mm/s)
  shear_distance_mm: 6.0
  damping: 0.5              # Cundall lambda_d

lab:                        # Table 1 and Table 2 of the paper
  materials: data/hulled_millet_materials.csv
  shear_strength: data/hulled_millet_shear_strength.csv

parameters:
  # A bond holds sigma_coh * R^2 (Eqs. 10-11); contact forces at these loads are
  # about sigma * d^2 = 30 kPa * (1.8 mm)^2 = 0.1 N, i.e. sigma_coh ~ 1e5 Pa.
  # Search two decades either side on a log scale.
  cohesion_pa: {low: 1.0e3, high: 1.0e6, scale: log}
  eta: {low: 0.0, high: 0.3, scale: linear}     # the paper found 0.05
  tie_cohesion: true        # sigma_coh = tau_coh, as in the paper
  tie_eta: true             # eta_r = eta_tw, as in the paper

objective: mean             # mean of the Eq. 25 relative errors over the three loads

optimizer:
  initial_points: 8
  budget: 30
  acquisition: gp_hedge
  seed: 0
  batch_size: 1

backend:
  name: dem
  fidelity: paper
  timestep: lab             # Table 1 time steps
  timeout_s: 86400
  seed: 0
  threads: 1

executor:
  kind: local
