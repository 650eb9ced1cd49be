# The pidt pipeline. Each stage runs `python stages/<name>.py` from the
# repository root and declares the params.yaml keys it reads and the code it
# runs (every pidt module its script can import: tests/test_runs.py checks),
# so DVC re-runs exactly the stages an edit affects. The training stages'
# resumable runs fingerprint the same lists (pidt.runs): a run that DVC
# re-runs because its code or params changed starts over.
#
# Real WOMD: point data.womd.train / data.womd.validation at your
# tf.Example shards; the synthesize stage's output is then unused, and
# extract reruns because its params changed.
stages:
  synthesize:
    cmd: python stages/synthesize.py
    deps:
      - stages/synthesize.py
      - src/pidt/__init__.py
      - src/pidt/config.py
      - src/pidt/errors.py
      - src/pidt/parallel.py
      - src/pidt/malloc.py
      - src/pidt/stage.py
      - src/pidt/io.py
      - src/pidt/datatypes.py
      - src/pidt/womd
    params:
      - synth
    outs:
      - data/synth

  extract:
    cmd: python stages/extract.py
    deps:
      - stages/extract.py
      - src/pidt/__init__.py
      - src/pidt/config.py
      - src/pidt/errors.py
      - src/pidt/parallel.py
      - src/pidt/malloc.py
      - src/pidt/stage.py
      - src/pidt/io.py
      - src/pidt/datatypes.py
      - src/pidt/extract.py
      - src/pidt/records.py
      - src/pidt/scenario_store.py
      - src/pidt/womd
      - data/synth
    params:
      - data
      - extract
    outs:
      - data/scenarios

  rollout:
    cmd: python stages/rollout.py
    deps:
      - stages/rollout.py
      - src/pidt/__init__.py
      - src/pidt/config.py
      - src/pidt/errors.py
      - src/pidt/parallel.py
      - src/pidt/malloc.py
      - src/pidt/stage.py
      - src/pidt/io.py
      - src/pidt/datatypes.py
      - src/pidt/episodes.py
      - src/pidt/expert.py
      - src/pidt/obs.py
      - src/pidt/obs_types.py
      - src/pidt/records.py
      - src/pidt/rewards.py
      - src/pidt/scenario_store.py
      - src/pidt/sim
      - src/pidt/fieldmetrics
      - src/pidt/womd
      - data/scenarios
    params:
      - sim
      - reward
      - obs
      - rollout
    outs:
      - data/expert

  train_dt:
    cmd: python stages/train_dt.py
    deps:
      - stages/train_dt.py
      - src/pidt/__init__.py
      - src/pidt/config.py
      - src/pidt/parallel.py
      - src/pidt/malloc.py
      - src/pidt/errors.py
      - src/pidt/stage.py
      - src/pidt/io.py
      - src/pidt/datatypes.py
      - src/pidt/episodes.py
      - src/pidt/obs_types.py
      - src/pidt/records.py
      - src/pidt/runs.py
      - src/pidt/train.py
      - src/pidt/data
      - src/pidt/models
      - src/pidt/sim
      - src/pidt/fieldmetrics
      - src/pidt/closed_loop.py
      - src/pidt/evaluate.py
      - src/pidt/expert.py
      - src/pidt/monitor.py
      - src/pidt/obs.py
      - src/pidt/policy.py
      - src/pidt/rewards.py
      - src/pidt/scenario_store.py
      - src/pidt/womd
      - data/expert
      # the held-out monitor scenarios (train.monitor_every)
      - data/scenarios
    params:
      - model
      - train
      - obs
      - sim
      - reward
      - evaluate.seeds
    outs:
      # Kept between runs so an interrupted stage resumes from its last
      # checkpoint; a run whose params, code or data changed starts over
      # (run.json, pidt.runs).
      - models/stage_one:
          persist: true
    plots:
      # persist: the curves of an interrupted run go on where its checkpoint
      # does (pidt.runs.trim_live_history), not from an empty folder.
      - metrics/train_dt:
          cache: false
          persist: true

  adapt:
    cmd: python stages/adapt.py
    deps:
      - stages/adapt.py
      - src/pidt/__init__.py
      - src/pidt/config.py
      - src/pidt/parallel.py
      - src/pidt/malloc.py
      - src/pidt/errors.py
      - src/pidt/stage.py
      - src/pidt/io.py
      - src/pidt/adapt.py
      - src/pidt/buffers.py
      - src/pidt/closed_loop.py
      - src/pidt/datatypes.py
      - src/pidt/episodes.py
      - src/pidt/expert.py
      - src/pidt/obs.py
      - src/pidt/obs_types.py
      - src/pidt/policy.py
      - src/pidt/records.py
      - src/pidt/rewards.py
      - src/pidt/runs.py
      - src/pidt/scenario_store.py
      - src/pidt/train.py
      - src/pidt/data
      - src/pidt/models
      - src/pidt/sim
      - src/pidt/fieldmetrics
      - src/pidt/womd
      - src/pidt/evaluate.py
      - src/pidt/monitor.py
      - data/scenarios
      - data/expert
      - models/stage_one
    params:
      - adapt
      - model
      - train
      - obs
      - policy
      - reward
      - rollout
      - sim
      - evaluate.seeds
    outs:
      # As stage one: resumed only while its params, code, data and stage
      # one's weights are unchanged.
      - models/stage_two:
          persist: true
    plots:
      - metrics/adapt:
          cache: false
          persist: true

  baselines:
    cmd: python stages/baselines.py
    deps:
      - stages/baselines.py
      - src/pidt/__init__.py
      - src/pidt/config.py
      - src/pidt/parallel.py
      - src/pidt/malloc.py
      - src/pidt/errors.py
      - src/pidt/stage.py
      - src/pidt/io.py
      - src/pidt/datatypes.py
      - src/pidt/episodes.py
      - src/pidt/closed_loop.py
      - src/pidt/evaluate.py
      - src/pidt/expert.py
      - src/pidt/monitor.py
      - src/pidt/obs.py
      - src/pidt/obs_types.py
      - src/pidt/policy.py
      - src/pidt/records.py
      - src/pidt/rewards.py
      - src/pidt/runs.py
      - src/pidt/scenario_store.py
      - src/pidt/train.py
      - src/pidt/baselines
      - src/pidt/data
      - src/pidt/env
      - src/pidt/models
      - src/pidt/sim
      - src/pidt/fieldmetrics
      - src/pidt/womd
      - data/scenarios
      - data/expert
    params:
      - baselines
      - sim
      - reward
      - obs
      - model.size
      - model.position_encoding
      - model.position_scale
      - model.tiny
      - model.small
      - model.large
      - evaluate.seeds
    outs:
      # As the other training stages: an interrupted run resumes, a run whose
      # params (its own family's), code or data changed starts over (run.json).
      - models/baselines:
          persist: true
    plots:
      - metrics/baselines:
          cache: false

  evaluate:
    cmd: python stages/evaluate.py
    deps:
      - stages/evaluate.py
      - src/pidt/__init__.py
      - src/pidt/config.py
      - src/pidt/parallel.py
      - src/pidt/malloc.py
      - src/pidt/errors.py
      - src/pidt/stage.py
      - src/pidt/io.py
      - src/pidt/adapt.py
      - src/pidt/buffers.py
      - src/pidt/closed_loop.py
      - src/pidt/datatypes.py
      - src/pidt/episodes.py
      - src/pidt/evaluate.py
      - src/pidt/expert.py
      - src/pidt/extract.py
      - src/pidt/fieldmetrics
      - src/pidt/obs.py
      - src/pidt/obs_types.py
      - src/pidt/pipeline_eval.py
      - src/pidt/policy.py
      - src/pidt/records.py
      - src/pidt/report.py
      - src/pidt/rewards.py
      - src/pidt/runs.py
      - src/pidt/scenario_store.py
      - src/pidt/train.py
      - src/pidt/viz.py
      - src/pidt/data
      - src/pidt/models
      - src/pidt/sim
      - src/pidt/stats
      - src/pidt/womd
      - src/pidt/baselines
      - src/pidt/env
      - src/pidt/monitor.py
      - data/scenarios
      - models/stage_one
      - models/stage_two
      - models/baselines
    params:
      - evaluate
      - baselines
      - policy
      - sim
      - reward
      - obs
      - model
      - train
      - adapt
      - data.womd.validation
    metrics:
      - metrics/eval_idm.json:
          cache: false
      - metrics/eval_playback.json:
          cache: false
    outs:
      - reports

# Learning visible: closed-loop off-road and failure (% of the held-out
# monitor scenarios, vs IDM agents; pidt.monitor) against the training step,
# one chart per stage and metric, one line per training seed. The y lists
# name evaluate.seeds' runs (tests/test_runs.py checks they match params.yaml).
plots:
  - stage_one_dt_offroad:
      title: Stage one DT, closed-loop off-road % on the monitor scenarios (vs IDM)
      x: step
      x_label: training step
      y_label: off-road %
      y:
        metrics/train_dt/dt-seed-0/plots/metrics/monitor/offroad.tsv: offroad
        metrics/train_dt/dt-seed-1/plots/metrics/monitor/offroad.tsv: offroad
        metrics/train_dt/dt-seed-2/plots/metrics/monitor/offroad.tsv: offroad
  - stage_one_dt_failure:
      title: Stage one DT, closed-loop failure % on the monitor scenarios (vs IDM)
      x: step
      x_label: training step
      y_label: failure %
      y:
        metrics/train_dt/dt-seed-0/plots/metrics/monitor/failure.tsv: failure
        metrics/train_dt/dt-seed-1/plots/metrics/monitor/failure.tsv: failure
        metrics/train_dt/dt-seed-2/plots/metrics/monitor/failure.tsv: failure
  - stage_one_bc_offroad:
      title: Stage one BC, closed-loop off-road % on the monitor scenarios (vs IDM)
      x: step
      x_label: training step
      y_label: off-road %
      y:
        metrics/train_dt/bc-seed-0/plots/metrics/monitor/offroad.tsv: offroad
        metrics/train_dt/bc-seed-1/plots/metrics/monitor/offroad.tsv: offroad
        metrics/train_dt/bc-seed-2/plots/metrics/monitor/offroad.tsv: offroad
  - stage_one_bc_failure:
      title: Stage one BC, closed-loop failure % on the monitor scenarios (vs IDM)
      x: step
      x_label: training step
      y_label: failure %
      y:
        metrics/train_dt/bc-seed-0/plots/metrics/monitor/failure.tsv: failure
        metrics/train_dt/bc-seed-1/plots/metrics/monitor/failure.tsv: failure
        metrics/train_dt/bc-seed-2/plots/metrics/monitor/failure.tsv: failure
  - stage_two_pidt_offroad:
      title: Stage two PiDT, closed-loop off-road % on the monitor scenarios (vs IDM)
      x: step
      x_label: training step
      y_label: off-road %
      y:
        metrics/adapt/seed-0/plots/metrics/monitor/offroad.tsv: offroad
        metrics/adapt/seed-1/plots/metrics/monitor/offroad.tsv: offroad
        metrics/adapt/seed-2/plots/metrics/monitor/offroad.tsv: offroad
  - stage_two_pidt_failure:
      title: Stage two PiDT, closed-loop failure % on the monitor scenarios (vs IDM)
      x: step
      x_label: training step
      y_label: failure %
      y:
        metrics/adapt/seed-0/plots/metrics/monitor/failure.tsv: failure
        metrics/adapt/seed-1/plots/metrics/monitor/failure.tsv: failure
        metrics/adapt/seed-2/plots/metrics/monitor/failure.tsv: failure
