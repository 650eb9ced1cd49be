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
