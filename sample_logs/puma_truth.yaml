# True arm-rest points of the bundled sample sessions (world frame, metres), and the
# motion that made them.  A valid `lcest simulate` truth file: e.g.
#   lcest simulate --geometry puma_true.yaml --truth puma_truth.yaml --session ref \
#     --samples 1200 --noise-deg 0.02 --seed 1 -o puma_ref.csv
# rewrites puma_ref.csv byte for byte (session k of the list used --seed k).
lcest: 1
rate_hz: 100.0
start_time: 1700000000.0
sessions:
  - name: ref
    contact: forearm_edge
    environment: {point: [0.660062975124, -0.19505, 0.712039984337]}
    motion:
      start: {joint1: 0.0, joint2: 0.3, joint3: -1.9, joint5: 0.3}
      sweep: {joint2: [-0.15, 0.15]}
      solve: [joint3]
    logs: [puma_ref.csv, puma_ref.bag, puma_ref_ros2]
  - name: b
    contact: forearm_edge
    environment: {point: [0.678063886594, 0.148169698995, 0.760731915001]}
    motion:
      start: {joint1: 0.5, joint2: 0.5, joint3: -2.2, joint5: 0.3}
      sweep: {joint2: [-0.15, 0.15]}
      solve: [joint3]
    logs: [puma_b.bag]
  - name: c
    contact: forearm_edge
    environment: {point: [0.489520754309, -0.453080092423, 0.573277631385]}
    motion:
      start: {joint1: -0.45, joint2: -0.1, joint3: -1.35, joint5: 0.3}
      sweep: {joint2: [-0.15, 0.15]}
      solve: [joint3]
    logs: [puma_c_ros2]
  - name: d
    contact: forearm_edge
    environment: {point: [0.640178161082, 0.492943801052, 0.6989885017]}
    motion:
      start: {joint1: 0.9, joint2: 0.15, joint3: -1.6, joint4: 0.5}
      sweep: {joint2: [-0.15, 0.15]}
      solve: [joint3]
    logs: [puma_d.csv]
  - name: e
    contact: forearm_edge
    environment: {point: [0.248743658834, -0.627238335075, 0.884271806706]}
    motion:
      start: {joint1: -0.9, joint2: 0.6, joint3: -2.0, joint6: 1.0}
      sweep: {joint2: [-0.15, 0.15]}
      solve: [joint3]
    logs: [puma_e.mcap]
