"""Package a training run as shipped weights: ``src/astrofeat/weights/<name>/`` with the checkpoint,
its data provenance in ``model.json`` and a model card ``README.md``.

The card is written from what the run recorded (config, steps, wall time, hardware, ``val.csv``) plus
a held-out evaluation table (``summary.md`` rows of ``astrofeat evaluate``) and free notes. The
training data are described by the render commands of session 2's synthetic world (``RENDER``;
checkpoints/README.md); pass ``--render-file`` for other data.

    python tools/ship_weights.py runs/lafe lafe --checkpoint best --eval-md eval_lafe.md --notes "..."
"""
from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

from astrofeat.models.registry import SHIPPED_DIR, load_checkpoint, save_checkpoint

RENDER = [
    "astrofeat render --pairs 1400 --size 512 --seed 101 --body procedural --body-seeds 1-16 --close-up 0.25 "
    "--light mix:same=0.3,easy=0.3,eq17=0.4 --split-val 0.05 --workers 2 data/train_proc16",
    "astrofeat render --pairs 150 --size 512 --seed 102 --body bennu --close-up 0.25 "
    "--light mix:same=0.3,easy=0.3,eq17=0.4 --split-val 0.05 --workers 2 data/train_bennu",
    "astrofeat render --pairs 150 --size 512 --seed 103 --body itokawa --close-up 0.25 "
    "--light mix:same=0.3,easy=0.3,eq17=0.4 --split-val 0.05 --workers 2 data/train_itokawa",
]
BODIES = "procedural seeds 1-16, Bennu, Itokawa (never Eros or 67P)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="run directory of `astrofeat train --out`")
    ap.add_argument("name", help="shipped name, e.g. lafe")
    ap.add_argument("--checkpoint", default="best",
                    help="subdirectory of RUN: best, best_mscore, last, or a kept copy such as snap/step_200")
    ap.add_argument("--eval-md", type=Path, help="markdown of the held-out evaluation for the card")
    ap.add_argument("--notes", default="", help="free text for the card's Notes section")
    ap.add_argument("--hardware-note", default="1 torch thread", help="appended to the recorded hardware")
    ap.add_argument("--render-file", type=Path, help="text file, one render command per line (default: RENDER)")
    ap.add_argument("--start-note", default="", help="what train.init was, when its name alone does not say")
    ap.add_argument("--teacher", default="hafe-r2d2 (shipped)", help="teacher description for students")
    args = ap.parse_args()

    if not (args.run / args.checkpoint / "model.safetensors").is_file():
        ap.error(f"--checkpoint {args.checkpoint}: {args.run / args.checkpoint} holds no model.safetensors")
    render = args.render_file.read_text().splitlines() if args.render_file else RENDER
    bodies = "see the render commands" if args.render_file else BODIES
    model = load_checkpoint(args.run / args.checkpoint)
    meta = {k: model.checkpoint_meta.get(k) for k in ("training", "data", "steps", "metrics", "notes")}
    last = json.loads((args.run / "last" / "trainer_state.json").read_text())
    teacher = args.teacher if (meta["data"] or {}).get("teacher") else None
    meta["data"] = {"datasets": [c.split()[-1] for c in render], "render_commands": render,
                    "teacher": teacher, "bodies": bodies}
    init = (meta["training"] or {}).get("config", {}).get("train", {}).get("init") or ""
    start = None
    if init:
        from astrofeat.models.peers import WEIGHTS

        start = {"init": init, **(WEIGHTS[init].provenance() if init in WEIGHTS else {}),
                 **({"description": args.start_note} if args.start_note else {})}
        meta["data"]["start_weights"] = start
    meta["notes"] = args.notes
    val_csv = args.run / "val.csv"  # absent where the run stopped before its first validation
    val = list(csv.DictReader(val_csv.read_text().splitlines())) if val_csv.is_file() else []
    dest = SHIPPED_DIR / args.name
    save_checkpoint(model, dest, meta)

    t = meta["training"]
    cfg = t["config"]
    n_params = sum(p.numel() for p in model.parameters())
    lines = [
        f"# Model card: {args.name}", "",
        f"Architecture `{model.checkpoint_meta['architecture']}` ({n_params:,} parameters), trained with "
        f"astrofeat {model.checkpoint_meta['astrofeat_version']}, torch {model.checkpoint_meta['torch_version']}.", "",
        "## Training", "",
        f"- loss: `{cfg['loss']['name']}` ({json.dumps(cfg['loss'].get('config') or {})})",
        f"- steps: {meta['steps']} of this checkpoint ({args.checkpoint}/), run stopped at step {last['step']}; "
        f"batch {t['batch']}, crop {t['crop']}², Adam lr {cfg['train']['lr']}, weight decay "
        f"{cfg['train']['weight_decay']}, seed {t['seed']}",
        f"- bf16 autocast: {t['bf16']}; hardware: {t['hardware']} ({args.hardware_note})",
        f"- wall time to this checkpoint: {t['wall_time_s'] / 60:.0f} min; whole run: {last['wall_time_s'] / 60:.0f} min",
        f"- data: {bodies}, rendered with:", "",
        *[f"      {c}" for c in render], ""]
    if teacher:
        lines.append(f"- teacher: {teacher} (eq. 13 distillation)")
    if start:
        what = (f"the pretrained peer `{init}`: {start['source']}; file `{start['file']}` of the "
                f"{start['distribution']} {start['version']} wheel, licence {start['licence']}, sha256 "
                f"`{start['sha256']}`" if "sha256" in start else (args.start_note or f"`{init}`"))
        lines.append(f"- start weights (`train.init`): {what}")
    lines += ["", "## Validation during training (deterministic val crops of the training datasets' val split)", ""]
    if val:
        keys = [k for k in val[0] if k != "step"]
        lines += ["| step | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
        lines += [f"| {r['step']} | " + " | ".join(f"{float(r[k]):.4g}" for k in keys) + " |" for r in val]
    else:
        lines.append(f"none: the run stopped at step {last['step']}, before its first validation "
                     f"(train.val_every {cfg['train']['val_every']})")
    if args.eval_md:
        lines += ["", "## Held-out evaluation", "", args.eval_md.read_text().rstrip()]
    if args.notes:
        lines += ["", "## Notes", "", args.notes]
    lines += ["", "Reproduce: the render commands above, then the training command in the README's Status section."]
    (dest / "README.md").write_text("\n".join(lines) + "\n")
    print("shipped", dest)


if __name__ == "__main__":
    main()
