"""Rollout: expert episodes (obs, action, reward, return-to-go) for every extracted training scenario.

Reads data/scenarios/train, writes data/expert/shard-*.array_record and
data/expert/manifest.json.
"""

from pathlib import Path

from pidt import expert
from pidt.io import atomic_dir, write_json
from pidt.stage import stage_main

IN = Path("data/scenarios/train")
OUT = Path("data/expert")


def run(params, args):
    with atomic_dir(OUT) as tmp:
        manifest = expert.run_expert_dataset(IN, tmp, params)
        write_json(tmp / "manifest.json", manifest)
    print(f"{manifest['num_episodes']} expert episodes, mean g_0 {manifest['return_to_go_0']['mean']:.1f}, "
          f"off-road steps {100 * manifest['sdc_offroad_step_rate']:.2f}%, "
          f"overlap steps {100 * manifest['sdc_overlap_step_rate']:.2f}%")


if __name__ == "__main__":
    raise SystemExit(stage_main(__doc__, run))
