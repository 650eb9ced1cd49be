# Parameters of the pidt pipeline. Schema, ranges and the reasons behind each
# default: src/pidt/config.py. Unknown keys are an error, not ignored.
# Change one for an experiment with `dvc exp run -S reward.overlap=-5`.

seed: 0

data:
  womd:
    # Glob patterns relative to the repository root. The defaults are the
    # synthetic scenarios the pipeline generates; for real WOMD v1.2 use the
    # tf.Example shards, e.g.
    #   train: /data/womd/v1.2/training_tfexample/*.tfrecord-*
    #   validation: /data/womd/v1.2/validation_tfexample/*.tfrecord-*
    train: data/synth/train/*.tfrecord
    validation: data/synth/validation/*.tfrecord
  max_num_objects: 128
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
  discount: 1.0            # 0..1; the paper's return-to-go is undiscounted

extract:
  train_fraction: 0.2      # paper: a 20% subset of the training split (by hash of scenario id)
  workers: 2               # worker processes over input files

obs:                       # the policy's observation (docs/observation.md)
  history: 10              # steps of SDC / obstacle history
  num_objects: 15          # nearest obstacles
  num_polylines: 30        # 30 x 10 = the paper's 300 closest roadgraph points
  points_per_polyline: 10
  roadgraph_candidates: 2000  # per-scenario preselection near the SDC's path

rollout:                   # expert rollouts (stage rollout)
  dynamics: bicycle        # bicycle | delta
  others: playback         # playback | idm
  batch_size: 8            # scenarios per jit(vmap) call
