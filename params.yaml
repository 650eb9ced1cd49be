# Parameters of the pidt pipeline. Schema, ranges and the reasons behind each
# default: src/pidt/config.py. Unknown keys are an error, not ignored.
# Change one for an experiment with `dvc exp run -S reward.overlap=-5`.
# Training seeds: evaluate.seeds (one run of each learned policy per seed).

data:
  womd:
    # Glob patterns relative to the repository root. The defaults are the
    # synthetic scenarios the pipeline generates; for real WOMD v1.2 use the
    # tf.Example shards, e.g.
    #   train: /data/womd/v1.2/training_tfexample/*.tfrecord-*
    #   validation: /data/womd/v1.2/validation_tfexample/*.tfrecord-*
    train: data/synth/train/*.tfrecord
    validation: data/synth/validation/*.tfrecord
  max_num_rg_points: 20000
  on_error: raise          # raise | skip (bad records are counted and skipped)

sim:
  init_steps: 11           # 10 past + 1 current step replayed from the log
  rollout_steps: 80        # controlled steps, 1..80
  dynamics:                # bicycle model
    dt: 0.1                # s
    max_accel: 6.0         # m/s^2
    max_steering: 0.3      # 1/m (curvature)

reward:                    # paper eqs. (3)-(5)
  imitation: 1.0           # per step while log divergence < threshold
  imitation_threshold_m: 0.2
  offroad: -2.0
  overlap: -10.0
  discount: 1.0            # 0 < discount <= 1; the paper's return-to-go is undiscounted

synth:                     # synthetic WOMD-format scenarios (stage synthesize)
  num_train: 1000          # scenarios in data/synth/train (extract keeps ~20%: ~200 episodes)
  num_validation: 64       # scenarios in data/synth/validation (disjoint generator seeds)
  scenarios_per_file: 8    # records per .tfrecord shard
  seed: 0                  # same seed -> byte-identical files
  workers: 2               # worker processes over shard files (same bytes for any value)
  num_dev: 0               # data/synth/dev: lever-choosing scenarios, disjoint from train and validation

extract:
  train_fraction: 0.2      # paper: a 20% subset of the training split (by hash of scenario id)
  workers: 2               # worker processes over input files
  monitor_scenarios: 16    # held-out training-split scenarios for the closed-loop curves (train.monitor_every)
  explore_scenarios: 96    # more held-out ones (data/scenarios/explore), where stage two explores (adapt.explore_pool held_out); 0 = none

obs:                       # the policy's observation (docs/observation.md)
  history: 10              # steps of SDC / obstacle history
  num_objects: 15          # nearest obstacles
  num_polylines: 30        # 30 x 10 = the paper's 300 closest roadgraph points
  points_per_polyline: 10
  roadgraph_candidates: 2000  # per-scenario preselection near the SDC's path
  roadgraph_stride: 4      # every 4th point (2 m): the 300 nearest reach ~40 m, not ~10 m (docs/model.md)
  route_points: 10         # the logged SDC path ahead (route conditioning); 0 = the paper's observation
  route_spacing_m: 4.0     # m between route points along the path (10 x 4 m = 40 m ahead)

rollout:                   # expert rollouts (stage rollout)
  dynamics: bicycle        # bicycle | delta
  others: playback         # playback | idm
  batch_size: 8            # scenarios per jit(vmap) call
  future_steps: 10         # the episode's own SDC positions ahead stored per step (PHNN targets)
  expert: tracking         # tracking | log_inverse (the paper's inverse kinematics; docs/model.md)
  tracking:                # feedback gains of the tracking expert
    lookahead_s: 1.5
    min_lookahead_m: 3.0
    time_constant_s: 2.0
    label_reference: time  # time | place: labels back toward the log at that step, or at the nearest logged place (k1: worse vs IDM)
    place_window_steps: 30 # place: the nearest logged point within this many steps of the current one
  noise:                   # DART-style recovery data: noisy copies labelled with the expert's correction
    copies: 3              # extra episodes per scenario; 0 = the paper's data
    lateral: 0.7           # m, sigma of the AR(1) path offset
    speed: 1.0             # m/s (0.3 before: the learner lagged from standstill, docs/model.md s rows)
    correlation: 0.97      # per 0.1 s step
    speed_fade: 0.0        # m/s: faster offsets x min(1, log speed / speed_fade) near stops; 0 = off (f1: no gain)
    seed: 0
    yield_labels:          # the noisy copies' labels yield (not the paper): accel bounded where TTC < ttc_s
      ttc_s: 0.0           # s; 0 = off (the labels keep the log's schedule)
      accel: -4.0          # m/s^2: the bound while yielding
      moving_speed: 0.5    # m/s: a slower SDC has no TTC
      before_fault_s: 0.0  # s: hindsight, states this soon before an at-fault collision of the episode yield; 0 = off
      fault_zone: 0.25     # share of the SDC's length that is its front (rear), for "at fault"

model:                     # Decision Transformer + PHNN (docs/model.md)
  size: tiny               # tiny | small | large (presets below)
  variant: dt              # dt: tokens (g, s, a) | bc: behaviour cloning, tokens (s, a)
  context: 10              # steps in the transformer's context (paper: 10)
  max_timestep: 80         # learned timestep embedding for 0..79
  return_scale: 80.0       # the return-to-go enters the model as g / return_scale
  action_token_dropout: 0.0  # training only: share of a_t tokens hidden (0 = the paper's DT)
  action_scale: [1.0, 0.01]  # (m/s^2, 1/m): action tokens and loss use asinh(a / scale); [6, 0.3] = bounds
  position_encoding: asinh # asinh | linear: positions enter as asinh(x / position_scale)
  position_scale: 5.0      # m
  tiny:                    # CPU default
    width: 64
    blocks: 2
    heads: 4
    mlp_ratio: 4
    dropout: 0.0           # 0.1 (the DT's) under-fits this 180 k-parameter model: 15.1 -> 11.5 % failure vs IDM on dev (docs/model.md d rows)
    point_width: 16        # per-point roadgraph MLP width (16: the encoder at a third of the cost, docs/model.md)
  small:                   # paper: 384 / 10 / 16, 22.8 M parameters
    width: 384
    blocks: 10
    heads: 16
    mlp_ratio: 4
    dropout: 0.1
    point_width: 64
  large:                   # paper: 512 / 15 / 16, 53.4 M parameters
    width: 512
    blocks: 15
    heads: 16
    mlp_ratio: 4
    dropout: 0.1
    point_width: 64
  phnn:                    # port-Hamiltonian refinement, paper eqs. 6-7
    enabled: true
    horizon: 5             # steps integrated ahead, supervised on the episode's own motion
    dt: 0.1                # s per integration step
    integrator: rk4        # rk4 | leapfrog
    hidden: 64             # energy-correction MLP width
    correction_scale: 0.1  # bound on |H - p^2/2m| relative to m (10 m/s)^2
    mass: 1.0              # kg; cancels out of the motion (sets the energy unit)

train:                     # AdamW, linear warmup + cosine decay (paper gives none)
  steps: 1500              # stage one (DT, BC); 1000 stops 2-4 m past the log's stops, 1500 ~ 2000 on dev (docs/model.md t rows)
  batch_size: 32           # sequences per step, global over all devices
  sequence: window         # window (model.context steps, the paper) | episode (whole episode, banded mask)
  action_loss: asinh       # asinh | bounds | yaw_rate (pidt.train.step_action_loss)
  correction_accel_weight: 1.0  # acceleration term on the noisy copies' corrected steps; 1 = like every step (docs/model.md c rows)
  overshoot_accel_weight: 1.0   # acceleration term where the prediction brakes less than its label; 1 = symmetric (the paper; docs/model.md u rows)
  lr: 0.0003
  end_lr_ratio: 0.1        # final lr = end_lr_ratio * lr
  warmup_steps: 50
  weight_decay: 0.1        # matrices only
  b1: 0.9
  b2: 0.95
  grad_clip: 1.0           # global gradient norm
  ema_decay: 0.0           # > 0: evaluate a debiased moving average of the weights (stage one); 0 = the last step's (docs/model.md w rows)
  phnn_weight: 0.1         # PHNN position loss weight (m^2); 0 = DT only
  checkpoint_every: 200
  keep_checkpoints: 2
  log_every: 10
  prefetch: 2              # batches loaded ahead on a background thread (overlaps the step; same batches); 0 = inline
  episode_cache: 1024      # episodes kept decoded by the window loader (LRU); the default's ~850 fit in ~2.3 GB
  monitor_every: 500       # closed-loop monitor (off-road / failure vs step) every N steps; 0 = off
  parallel_runs: 2         # runs trained side by side in worker processes, each pinned to its own cores (pidt.parallel); 1 = one after another

policy:                    # closed-loop DT policy
  target_return: 80.0      # initial return-to-go, decreased by each reward
  refine: false            # apply the PHNN-refined action (the paper: true); off: measured worse (docs/stage_two.md)

adapt:                     # stage two: online imitative RL (paper Alg. 1)
  oirl: true               # exploration rollouts of the policy in the second half
  phnn: true               # joint DT + PHNN training; PHNN-refined actions
  num_scenarios: 48        # scenarios rolled out, cycled over the training set (96 x 50: better on dev, over the 30 min: docs/model.md g rows)
  buffer_transitions: 1280 # A: D_trans capacity (transitions); full -> relabel -> D_traj
  traj_capacity: 256       # episodes kept in D_traj (FIFO)
  iterations: 100          # training steps per D_trans fill (paper: 1000); 4 fills at 48 scenarios = 400 steps
                           # (175, policy labels: -0.9 pp failure vs IDM on dev 0-1023, -0.3 on 1024-2047; +~3 min; docs/model.md s rows)
                           # (175, expert labels, against 100 with them: -0.4 / -0.1 pp, ties; docs/model.md ds7 and dgb rows)
  lr: 0.0001
  warmup_steps: 20
  ema_decay: 0.0           # > 0: evaluate (and explore with) a moving average of stage two's weights; 0 = the last step's
  overshoot_accel_weight: 1.0  # stage two's train.overshoot_accel_weight (its own, as adapt.lr); 1 = symmetric (the paper)
  explore_target_return: 80.0  # return-to-go of exploration rollouts: a number | expert (mean expert g_0)
  explore_labels: expert   # expert (DAgger: the expert's correction at visited states) | policy (the paper)
                           # (expert: -0.9 / -0.7 pp failure vs IDM on dev 0-1023 / 1024-2047, no added steps; docs/model.md dgb rows)
  explore_rtg: hindsight   # return-to-go labels of the explorations: hindsight (the paper) | conditioned (what the policy was fed)
  explore_others: playback # other agents of the exploration rollouts: playback (the paper) | idm
  offline_ratio: 0.5       # share of each batch from stage one's whole expert data; 0 = the paper (docs/model.md o rows)
  explore_ratio: 0.0       # share of each batch from the explorations' episodes in D_traj (DAgger windows); 0 = the paper (D_traj uniform)
  explore_candidates: 1    # k: drive k x the scenarios, keep the worst-driven (lowest returns); 1 = the paper (c rows: no gain)
  explore_pool: held_out   # where explorations drive: train (the paper's training scenarios) | held_out (data/scenarios/explore)
                           # (held_out: -0.44 pp failure vs IDM, -0.24 vs playback on 2048 dev scenarios, no added steps; docs/model.md ho rows)
  explore_noise:           # AR(1) Gaussian noise on the explorations' executed action; sigma 0 = off (the paper)
    accel: 0.0             # sigma, m/s^2
    curvature: 0.0         # sigma, 1/m
    correlation: 0.9       # AR(1) coefficient per 0.1 s step
    seed: 0
    copies: 1              # explorations per scenario, each with its own noise (needs a sigma > 0)
  explore_yield:           # the explorations' DAgger labels yield (as rollout.noise.yield_labels; needs explore_labels expert)
    ttc_s: 0.0             # s; 0 = off (the expert's labels keep the log's schedule)
    accel: -4.0            # m/s^2: the bound while yielding
    moving_speed: 0.5      # m/s: a slower SDC has no TTC
    before_fault_s: 0.0    # s: hindsight, states this soon before an at-fault collision of the exploration yield; 0 = off
    fault_zone: 0.25       # share of the SDC's length that is its front (rear), for "at fault"
  hes:                     # hybrid experience sampling (Sec. IV-C)
    enabled: true
    capacity: 512          # windows in each of D_single / D_overall
    every: 16              # episodes between priority refreshes
    ratio: 0.25            # share of each batch drawn from the HES buffers
    pool: all              # where refreshes look for high-loss windows: traj (D_traj, the paper) | all (+ stage one's data)
    priority_steps: executed  # steps that rank a window: all (the paper) | executed (labelled with the executed action; docs/model.md h rows)
  parallel_runs: 1         # seeds side by side in worker processes; 1 = one after another (sooner on a clean clone)
  shared_cores: true       # parallel_runs > 1: every worker on both cores, the numbers of parallel_runs 1 (3 workers: sooner with a warm compilation cache, later on a clean clone)

evaluate:                  # closed-loop evaluation (Tables II-III)
  seeds: [0, 1, 2]         # training seeds; results are mean +- std over them
  batch_size: 8            # scenarios per jit(vmap) call
  worst_n: 3               # worst scenarios rendered to reports/worst
  precision: float32       # learned policies' weights: float32 | bfloat16 | int8 (deployed controller)
  parallel_runs: 2         # policies evaluated side by side in worker processes (as train.parallel_runs)
  field_metrics:           # metrics other benchmarks report, beside the paper's (docs/metrics.md)
    arrival_thresholds: [0.75, 0.8, 0.85, 0.9, 0.95]  # AR_x: progress > x, no off-road, no collision
    moving_speed: 0.5      # m/s: slower counts as stationary (at-fault rule; no TTC for a standing SDC)
    fault_zone: 0.25       # share of the SDC's length that is its front (rear) zone
    ttc_bound_s: 0.95      # time to collision below this: an unsafe step (nuPlan)
    ttc_horizon_s: 3.0     # cap of the per-scenario minimum TTC
    red_light_lateral_m: 2.0    # crossing a stop point within this distance across the lane
    red_light_follow_steps: 20  # steps after the crossing that decide which lane the SDC took
    direction_window_steps: 10  # driving-direction compliance (nuPlan): 1 s windows
    direction_lane_radius_m: 1.75  # lane points this near; the best aligned with the motion is its lane
    direction_ok_m: 2.0    # at most this far against the lane in a window: 1.0
    direction_bad_m: 6.0   # below this: 0.5, else 0.0
    min_progress: 0.2      # "making progress": route progress ratio at least this
    intention:             # SDC intention classes (WOMD trajectory-type thresholds)
      stationary_speed: 2.0         # m/s, both end speeds below
      stationary_displacement_m: 5.0
      straight_heading_deg: 30.0
      uturn_behind_m: 5.0
    comfort:               # nuPlan's comfort bounds
      min_lon_accel: -4.05 # m/s^2
      max_lon_accel: 2.4   # m/s^2
      max_lat_accel: 4.89  # m/s^2
      max_lon_jerk: 4.13   # m/s^3
      max_yaw_rate: 0.95   # rad/s
      max_yaw_accel: 1.93  # rad/s^2
      window: 5            # steps of the least-squares derivative (odd)
      jerk_window: 15      # steps of the jerk's derivative (odd; nuPlan's 15)
    score:                 # weights of the aggregate score's soft terms (nuPlan)
      progress: 5.0
      ttc: 5.0
      comfort: 2.0

baselines:                 # the other rows of Tables II-III (stage baselines, docs/baselines.md)
  # Rows trained (one run per seed in evaluate.seeds) and scored by evaluate.
  rows: [wayformer, bc_delta, bc_delta_discrete, dqn_idm, dqn_playback, ppo, dqfd, sac, bc_sac]
  hidden: 256              # head MLP width on the DT's scene encoder token (model.size preset)
  num_envs: 16             # scenarios played together per training rollout (80 steps each)
  reward_scale: 0.1        # rewards enter the RL losses scaled (returns stay in the paper's units)
  greedy_every: 4          # iterations between greedy closed-loop checks (learning curves)
  greedy_envs: 16          # training scenarios of those checks (never validation)
  parallel_runs: 2         # (row, seed) runs side by side in worker processes (as train.parallel_runs)
  checkpoint_every: 8      # iterations between checkpoints of the whole training state
  bins:                    # discrete action spaces (paper: not given), bin centres, ascending
    accel: [-6.0, -2.0, -0.5, 0.0, 0.5, 2.0, 6.0]                       # m/s^2 } bicycle discrete:
    curvature: [-0.2, -0.08, -0.03, -0.01, 0.0, 0.01, 0.03, 0.08, 0.2]  # 1/m   } 7 x 9 = 63 actions
    dx: [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.7, 1.8,
         1.9, 2.0, 2.1, 2.2, 2.3, 2.4, 2.5, 2.6, 2.7, 2.8, 2.9, 3.0]    # m per step } delta discrete:
    dy: [-0.02, -0.005, 0.0, 0.005, 0.02]                               # m per step } one head each
    dyaw: [-0.1, -0.04, -0.015, -0.005, 0.0, 0.005, 0.015, 0.04, 0.1]   # rad per step }
  bc:                      # BC Delta, BC Delta discrete, Wayformer-style (expert steps)
    steps: 300
    batch_size: 64
    lr: 0.001
    horizon: 10            # Wayformer-style: future positions predicted (<= rollout.future_steps)
  dqn:                     # double DQN, target network, replay
    iterations: 32         # rollouts of num_envs episodes, each followed by updates_per_iteration updates
    iterations_idm: 32     # the row trained vs IDM (IDM env steps cost ~10x)
    updates_per_iteration: 96  # 16 x 24 before: too few updates to learn (docs/baselines.md)
    batch_size: 64
    lr: 0.0005
    discount: 0.95
    target_every: 40       # updates between target-network copies
    epsilon_start: 1.0
    epsilon_end: 0.05
    epsilon_fraction: 0.5  # share of the env steps epsilon decays over
    replay_capacity: 20480 # the most recent transitions (half of a run's 40,960)
    n_step: 5              # > 1: adds the n-step double-Q TD loss (multi-step target); 1 = plain DQN
    n_step_weight: 1.0
    one_step_weight: 1.0   # 0 = the n-step target alone (19 % faster updates; +8 pp dev failure: docs/baselines.md)
  dqfd:                    # DQN + expert replay, n-step returns, large-margin loss
    iterations: 16
    iterations_idm: 8
    updates_per_iteration: 24
    batch_size: 64
    lr: 0.0005
    discount: 0.95
    target_every: 40
    epsilon_start: 1.0
    epsilon_end: 0.05
    epsilon_fraction: 0.5
    replay_capacity: 20480
    pretrain_updates: 150  # expert batches only, before the first rollout
    demo_ratio: 0.25       # share of each batch from the expert replay
    n_step: 5
    n_step_weight: 1.0
    one_step_weight: 1.0   # DQfD's loss: one-step + n-step + margin + L2
    margin: 0.8
    margin_weight: 1.0
    weight_decay: 0.00001
  ppo:                     # clipped surrogate, GAE, on-policy batches
    iterations: 12
    epochs: 2
    minibatch_size: 128
    lr: 0.0003
    discount: 0.95
    gae_lambda: 0.9
    clip: 0.2
    value_weight: 0.5
    entropy_weight: 0.001
  sac:                     # tanh-Gaussian actor, twin critics, entropy tuning; bc_* for BC-SAC
    iterations: 16
    updates_per_iteration: 16
    batch_size: 64
    lr: 0.0003
    alpha_lr: 0.0003
    discount: 0.95
    tau: 0.01
    init_temperature: 0.1
    target_entropy: null   # null = -action_dim
    replay_capacity: 20480
    bc_weight: 1.0
    bc_batch_size: 32
