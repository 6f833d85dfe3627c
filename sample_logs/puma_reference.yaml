# Independently measured contact point of session `ref` (for lcest calibrate --reference).
# It is the true point plus a seeded measurement error of 1 mm std per axis.
lcest: 1
references:
  - log: puma_ref.csv
    contact: forearm_edge
    point: [0.66022444341, -0.193835887125, 0.710986869823]
    std: 0.002
