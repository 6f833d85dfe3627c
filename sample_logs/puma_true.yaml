# True PUMA 560 forearm edge (what the sample logs were simulated with).
lcest: 1
robot: puma560
contacts:
  - name: forearm_edge
    link: link3
    shape: {type: edge, point: [0.06, -0.045, 0.0], direction: [0.0, 0.0, 1.0]}
    environment: point
