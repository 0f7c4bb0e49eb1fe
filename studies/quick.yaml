# The README's main job: the paper's data, all six moisture contents, at the
# "quick" fidelity (box scaled by 0.35, about 750 spheres, 2.5 mm/s, 2.5 mm of
# shear) with inertia mass-scaled by 400 instead of its 100 and the shear's time
# step at 0.8 of Eq. 23 instead of 0.5, six replicate samples shared by the
# moistures, a surrogate of tau per load shared by the moistures, and a small
# budget; then `calib validate` runs the calibrated parameters on three fresh
# samples.
name: quick
description: Hulled millet, six moisture contents, quick fidelity with mass scaling x400 and a shear time step of 0.8 x Eq. 23, 6 replicate samples shared by the moistures, 6 trials per moisture content proposed through a surrogate of tau per load.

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
  initial_points: 3         # a Latin hypercube of 3 per moisture (18 points in all)
  budget: 6
  acquisition: gp_hedge     # (used by the initial design only: the tau surrogate has its own EI)
  seed: 0
  batch_size: 2             # two candidates at a time per moisture
  share_moistures: true     # after the initial points, one model over moisture x parameters
  # the GP models tau at each load (smooth in the parameters), not the kinked objective,
  # and the objective's expected improvement is computed through it: on an emulator of
  # this job (benchmarks/search_emulator.txt) the calibrated error falls from 5.15 +- 0.44
  # to 3.07 +- 0.13 % with these 6 trials (the emulator's floor: 1.72 %)
  surrogate: tau

backend:
  name: dem
  # deposition to an unbalanced force of 1e-2 instead of the paper's 1e-3 (0.69x the
  # steps); benchmarks/noise.txt compares the two on the same seeds
  # and inertia scaled by 400 instead of the preset's 100: half the steps of a run, and room
  # for four samples in the time of two; on 16 samples sheared at both, tau_max moves by
  # -2.2 +- 0.9 % near the calibrated parameters (10 kPa, eta 0.12) and by -0.2 +- 0.9 %
  # at eta 0.05 (benchmarks/mass_scale.txt, mass_scale-eta0.05.txt)
  # and the shear stepped at 0.8 x Eq. 23 instead of 0.5 (0.63x the steps; the samples are
  # still deposited at 0.5): on the same 16 samples tau_max moves by +1.2 +- 0.8 % (eta 0.12)
  # and +1.4 +- 0.9 % (eta 0.05) against 0.5 (benchmarks/mass_scale-dt.txt, -dt-eta0.05.txt)
  fidelity: {preset: quick, deposit_unbalanced: 1.0e-2, mass_scale: 400, timestep_factor: 0.8, deposit_timestep_factor: 0.5}
  replicates: 6             # six samples; a trial is scored on the mean over them (its scatter:
                            # 0.42 +- 0.09 / 0.47 +- 0.06 of one sample's, benchmarks/mass_scale-dt.txt)
  # every moisture runs on the same six samples, deposited with the material of
  # 23.6 % (the middle of the lab's friction angles, 37.5-42.2 deg): 6 depositions
  # instead of 36, and 3 instead of 18 for `calib validate`; each run shears with its
  # own moisture's material. What it moves: benchmarks/shared_samples.txt
  shared_samples_moisture_pct: 23.6
  timestep: fidelity        # mass scaling allows a larger step than Table 1's
  timeout_s: 600
  seed: 0
  threads: 1

executor:
  kind: local
  workers: 2

validation:
  samples: 3                # `calib validate`: three fresh samples per moisture (seeds from 1 000 000 on)
