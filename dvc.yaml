# The pidt pipeline. Each stage runs `python stages/<name>.py` from the
# repository root and declares the params.yaml keys it reads, so DVC re-runs
# exactly the stages an edit affects.
#
# Real WOMD: point data.womd.train / data.womd.validation at your
# tf.Example shards; the synthesize stage's output is then unused, and
# extract reruns because its params changed.
stages:
  synthesize:
    cmd: python stages/synthesize.py
    deps:
      - stages/synthesize.py
      - src/pidt/womd/synth.py
      - src/pidt/womd/features.py
      - src/pidt/womd/tfrecord.py
    params:
      - synth
    outs:
      - data/synth

  extract:
    cmd: python stages/extract.py
    deps:
      - stages/extract.py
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
      - src/pidt/expert.py
      - src/pidt/obs.py
      - src/pidt/rewards.py
      - src/pidt/episodes.py
      - src/pidt/sim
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
      - src/pidt/runs.py
      - src/pidt/train.py
      - src/pidt/models
      - src/pidt/data
      - data/expert
    params:
      - seed
      - model
      - train
      - obs
      - evaluate.seeds
    outs:
      # Kept between runs so an interrupted stage resumes from its last
      # checkpoint (a run whose params or data changed starts over: run.json).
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
      - src/pidt/adapt.py
      - src/pidt/buffers.py
      - src/pidt/closed_loop.py
      - src/pidt/policy.py
      - src/pidt/train.py
      - src/pidt/models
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
      - evaluate.seeds
    outs:
      - models/stage_two:
          persist: true
    plots:
      - metrics/adapt:
          cache: false
          persist: true

  evaluate:
    cmd: python stages/evaluate.py
    deps:
      - stages/evaluate.py
      - src/pidt/evaluate.py
      - src/pidt/pipeline_eval.py
      - src/pidt/report.py
      - src/pidt/viz.py
      - src/pidt/sim
      - data/scenarios
      - models/stage_one
      - models/stage_two
    params:
      - evaluate
      - policy
      - sim
    metrics:
      - metrics/eval_idm.json:
          cache: false
      - metrics/eval_playback.json:
          cache: false
    outs:
      - reports
