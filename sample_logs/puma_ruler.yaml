# Ruler-measured forearm edge: 2.5 cm off in-plane, 3 cm along the edge, tilted 3 and 2 deg.
lcest: 1
robot: puma560
contacts:
  - name: forearm_edge
    link: link3
    shape: {type: edge, point: [0.085, -0.045, 0.03], direction: [0.052407779283, 0.034920769492, 1.0]}
    environment: point
    prior: {point: 0.03, direction_deg: 5}
