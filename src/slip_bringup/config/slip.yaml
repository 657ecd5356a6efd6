# Parameters of the slip-stack nodes (ros2 run ... --ros-args --params-file config/slip.yaml). The keys
# match the nodes in any namespace (/**/slip_sim), so namespace:=hopper1 takes the same file.
/**/slip_sim:
  ros__parameters:
    model: 2d                   # 2d (Bhounsule et al.) or 3d (Carver et al. sprinter)
    real_time_factor: 1.0       # sim seconds per wall second
    lockstep: false             # true: step as fast as the controller answers
    steps: 0                    # 0 = until shut down
    initial_vx: 2.5             # m/s, the paper's Fig. 6 initial condition
    initial_z: 1.075            # m
    actuation_margin: 0.010     # s subtracted from the fall time for placing the leg
    min_budget: 0.020           # s, the controller always gets at least this
    fallback: lqr               # lqr (one-step LQR for the apex) | hold_last | nominal, applied on a miss
    on_fall: reset              # reset | stop
    perturb_every: 0            # random apex perturbation every N steps (0 = none)
    perturb_std_vx: 0.1         # m/s
    perturb_std_z: 0.01         # m
    perturb_seed: 0
    startup_settle: 0.5         # s after the controller is matched before the first apex
    stall_threshold: 0.020      # s: a miss whose deadline timer fired this late is a machine stall
/**/slip_controller:
  ros__parameters:
    controller: nlqr-p2         # dlqr | nlqr-p2 | nlqr-gp | nlqr-nn | nlqr-exact | deadbeat | nlqr-*-kd
    model: 2d
    transport_margin: 0.005     # s, least time reserved for the answer to reach the simulator (the node
                                # reserves the measured p99 apex delivery delay when that is larger)
    warn_miss_ratio: 0.001
    error_miss_ratio: 0.05
    warn_solve_p99: 0.050       # s
    error_solve_p99: 0.100      # s
/**/slip_recorder:
  ros__parameters:
    flush_period: 0.5           # s: what a crash can lose at most (plus one batch)
    drain_period: 0.25          # s: take messages in batches mid-way between apexes (0: wake for each one)
