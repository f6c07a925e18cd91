"""Training machinery: data streams and worker seeds, every model trains, exact resume, the non-finite
guard, strict configs, the CLI. Runs on a tiny homography-pair dataset with exact flows."""
from __future__ import annotations

import copy
import csv
import json
import math
import os
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from torch.utils.data import DataLoader, Dataset

from astrofeat.config import ConfigError
from astrofeat.data.augment import AugmentConfig
from astrofeat.data.homography_pairs import value_noise, write_homography_pairs
from astrofeat.data.torch_datasets import (PairTrainingSet, PairValidationSet, SingleImageSet, StreamSampler,
                                           collate, image_splits, worker_init_fn)
from astrofeat.train.config import TrainConfig, TrainSection, load_train_config
from astrofeat.config import config_differences
from astrofeat.train.loop import Trainer
from astrofeat.train.runtime import cpu_has_bf16_matmul, use_bf16

SIZE = 112


def write_tiny_dataset(root: Path, seed: int = 0) -> Path:
    """Six homography pairs (two in val) of procedural textures with exact flows, two unpaired images."""
    rng = np.random.default_rng(seed)
    return write_homography_pairs(root, [value_noise(rng, SIZE, SIZE) for _ in range(6)], seed=seed, val_pairs=2,
                                  unpaired=[value_noise(rng, SIZE, SIZE) for _ in range(2)], name="tiny")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("tiny") / "ds")


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    """A tiny rendered world (procedural body, exact flows): 6 pairs of 96 px, 2 of them val."""
    from astrofeat.world.config import RenderConfig
    from astrofeat.world.job import render_dataset

    old = os.environ.get("ASTROFEAT_CACHE_DIR")
    os.environ["ASTROFEAT_CACHE_DIR"] = str(tmp_path_factory.getbasetemp() / "cache")  # not the user's cache
    try:
        return render_dataset(tmp_path_factory.mktemp("rendered") / "ds", RenderConfig(
            pairs=6, size=96, seed=7, detail_faces=5000, light="same", split_val=0.34, progress=False),
            contact_sheet=False)
    finally:
        if old is None:
            os.environ.pop("ASTROFEAT_CACHE_DIR", None)
        else:
            os.environ["ASTROFEAT_CACHE_DIR"] = old


@pytest.fixture(autouse=True)
def one_thread():
    """Two cores shared by several test processes: one torch thread is fastest and deterministic."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


AUG = {"min_edge": 72, "max_edge": 112}


def overrides(tiny: Path, steps: int = 20, **extra) -> list[str]:
    o = {"data.datasets": f"[{tiny}]", "data.crop": 64, "data.workers": 0, "data.val_max": 2,
         "data.augment.min_edge": AUG["min_edge"], "data.augment.max_edge": AUG["max_edge"],
         "train.steps": steps, "train.batch": 2, "train.val_every": steps, "train.checkpoint_every": 5,
         "train.log_every": 1, "runtime.progress": "false", "runtime.bf16": "off"}
    o.update(extra)
    return [f"{k}={v}" for k, v in o.items()]


def small_loss(name: str) -> dict:
    """Loss settings scaled to 64 px crops."""
    return {"r2d2": {"loss.config.n_rep": 8, "loss.config.r_neg": 6, "loss.config.kappa_warmup_steps": 10},
            "disk": {}, "distill": {}}[name]


#: a narrow HAFE-R2D2 for the tests of the machinery (the real widths train in the every-model test)
NARROW = {"model.config.down": "[8,8,8,8,8]", "model.config.up": "[8,8,8]", "model.config.unet_out": 16,
          "model.config.descriptor_dim": 16}


def config(tiny: Path, model: str, loss: str, steps: int = 20, teacher: str = "", narrow: bool = False, **extra):
    o = {"model.name": model, "loss.name": loss, **small_loss(loss), **(NARROW if narrow else {}), **extra}
    if teacher:
        o["distill.teacher"] = teacher
    return load_train_config(None, overrides(tiny, steps, **o))


@pytest.fixture(scope="module")
def teacher(tmp_path_factory) -> str:
    """An untrained, narrow HAFE-R2D2 checkpoint (128-d descriptors like the student's): distillation
    mechanics need a frozen teacher, not a good one."""
    from astrofeat.models.registry import build, save_checkpoint

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("teacher") / "hafe-r2d2"
    narrow = {"down": [8, 8, 8, 8, 8], "up": [8, 8, 8], "unet_out": 16, "descriptor_dim": 128}
    save_checkpoint(build("hafe-r2d2", narrow), path, {"notes": "untrained, for tests"})
    return str(path)


# ------------------------------------------------------------------ data streams


def test_stream_is_a_function_of_seed_and_sample_number(tiny):
    aug = AugmentConfig(**AUG)
    a = PairTrainingSet(tiny, "train", aug, 64, seed=3)
    b = PairTrainingSet(tiny, "train", aug, 64, seed=3)
    assert len(a) == 4 + 2  # 4 train pairs + 2 unpaired images as H_rnd pairs
    for n in (0, 5, 17):  # 17: a later epoch
        x, y = a[n], b[n]
        assert torch.equal(x["image1"], y["image1"]) and torch.equal(x["aflow"].nan_to_num(-1), y["aflow"].nan_to_num(-1))
    assert not torch.equal(a[0]["image1"], a[1]["image1"])
    # epoch e visits every source once, in a permutation of its own
    firsts = [a._stream(n) for n in range(len(a))]
    seconds = [a._stream(n) for n in range(len(a), 2 * len(a))]
    assert sorted(firsts) == sorted(seconds) == list(range(len(a))) and firsts != seconds
    assert not torch.equal(PairTrainingSet(tiny, "train", aug, 64, seed=4)[0]["image1"], a[0]["image1"])


def test_hard_light_pairs_repeat_within_an_epoch(tiny, tmp_path):
    from astrofeat.dataset.format import PairRecord

    rec = lambda a, b: PairRecord("x", "y", 10.0, a, b, 0.1, 1, "f.npz")
    assert [rec(a, b).hard_light() for a, b in ((0, 0), (19.9, -29.9), (20, 0), (0, -30), (math.nan, math.nan))] \
        == [False, False, True, True, False]
    root = tmp_path / "ds"
    shutil.copytree(tiny, root)
    rows = list(csv.DictReader(open(root / "pairs.csv")))
    train = [r for r in rows if r["split"] == "train"]
    train[0]["light_alpha_deg"], train[0]["light_beta_deg"] = "5.0", "90.0"  # hard
    train[1]["light_alpha_deg"], train[1]["light_beta_deg"] = "5.0", "10.0"  # easy
    with open(root / "pairs.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    aug = AugmentConfig(**AUG)
    plain = PairTrainingSet(root, "train", aug, 64, seed=0)
    more = PairTrainingSet(root, "train", aug, 64, seed=0, hard_light_repeat=3)
    assert len(more) == len(plain) + 2
    hard = [i for i, s in enumerate(more.sources) if s.pair is not None and s.pair.hard_light()]
    assert len(hard) == 3 and {more.sources[i].pair.name for i in hard} == {f"{train[0]['image1']}_{train[0]['image2']}"}
    epoch = [more._stream(n) for n in range(len(more))]
    assert sum(i in hard for i in epoch) == 3
    with pytest.raises(ValueError, match="hard_light_repeat"):
        PairTrainingSet(root, "train", aug, 64, hard_light_repeat=0)


def test_loader_batches_do_not_depend_on_workers(tiny):
    ds = PairTrainingSet(tiny, "train", AugmentConfig(**AUG), 64, seed=0)

    def batches(workers):
        dl = DataLoader(ds, batch_sampler=StreamSampler(2, 6, start_step=2), num_workers=workers, collate_fn=collate,
                        worker_init_fn=worker_init_fn, generator=torch.Generator().manual_seed(0))
        return [b["image1"] for b in dl]

    one, two = batches(0), batches(2)
    assert len(one) == 4 and all(torch.equal(x, y) for x, y in zip(one, two))


class _GlobalRandom(Dataset):
    def __len__(self):
        return 8

    def __getitem__(self, i):
        info = torch.utils.data.get_worker_info()
        return torch.tensor([float(np.random.randint(1 << 30)), float(info.id)])


def test_worker_seeds_differ():
    dl = DataLoader(_GlobalRandom(), batch_size=1, num_workers=2, worker_init_fn=worker_init_fn,
                    generator=torch.Generator().manual_seed(0))
    rows = torch.cat(list(dl))
    first = {int(w): v for v, w in rows.tolist()[::-1]}  # each worker's first draw
    assert len(first) == 2 and first[0] != first[1]


def test_stream_sampler_ranks_are_disjoint():
    r0 = [n for b in StreamSampler(4, 3, rank=0, world_size=2) for n in b]
    r1 = [n for b in StreamSampler(4, 3, rank=1, world_size=2) for n in b]
    assert not set(r0) & set(r1) and sorted(r0 + r1) == list(range(24))
    assert list(StreamSampler(2, 5, start_step=3)) == [[6, 7], [8, 9]]


def test_validation_and_single_image_sets(tiny):
    val = PairValidationSet(tiny, "val", AugmentConfig(**AUG), 64)
    assert len(val) == 2 and torch.isfinite(val[0]["aflow"]).all(-1).float().mean() > 0.5
    splits = image_splits(PairValidationSet(tiny, "val").datasets[0])
    assert splits["h00000a"] == "val" and splits["u00000"] == "train" and splits["h00003b"] == "train"
    single = SingleImageSet(tiny, "train", AugmentConfig(**AUG, student_gain=1.3), 64, seed=0)
    assert len(single) == 8 + 2
    item = single[3]
    assert item["teacher"].shape == item["student"].shape == (1, 64, 64)
    v = SingleImageSet(tiny, "val", AugmentConfig(**AUG), 64, train=False)
    assert len(v) == 4 and torch.equal(v[0]["teacher"], v[0]["student"])


# ------------------------------------------------------------------ training


MODELS = [("hafe-r2d2", "r2d2"), ("hafe-disk", "disk"), ("r2d2-vgg", "r2d2"), ("lafe", "distill"),
          ("lafe-sm", "distill")]


@pytest.mark.parametrize("model,loss", MODELS)
def test_twenty_steps_of_every_model(rendered, teacher, tmp_path, model, loss):
    import astrofeat

    cfg = config(rendered, model, loss, teacher=teacher if loss == "distill" else "", **{"train.checkpoint_every": 10,
                 "data.augment.min_edge": 64, "data.augment.max_edge": 96})
    before = {k: v.clone() for k, v in Trainer(cfg, tmp_path / "init").model.state_dict().items()}
    summary = Trainer(cfg, tmp_path / "run").fit()
    assert summary["step"] == 20 and summary["skipped"] == 0
    rows = list(csv.DictReader(open(tmp_path / "run" / "train.csv")))
    assert len(rows) == 20 and all(math.isfinite(float(r["loss"])) for r in rows)
    val = list(csv.DictReader(open(tmp_path / "run" / "val.csv")))
    assert len(val) == 1 and 0.0 <= float(val[0]["m_score"]) <= 1.0
    if loss == "distill":
        assert math.isfinite(float(val[0]["neg_val_loss"]))
    trained = astrofeat.load(str(tmp_path / "run" / "last"))
    assert trained.checkpoint_meta["steps"] == 20
    assert trained.checkpoint_meta["training"]["config"]["model"]["name"] == model
    changed = [k for k, v in trained.state_dict().items() if v.is_floating_point() and not torch.equal(v, before[k])]
    assert changed, "training changed no weight"
    assert (tmp_path / "run" / "config.yaml").is_file() and (tmp_path / "run" / "best" / "model.json").is_file()


def test_frozen_norm_statistics_normalise_by_the_batch_and_keep_the_running_statistics():
    from astrofeat.train.loop import frozen_norm_statistics

    net = torch.nn.Sequential(torch.nn.Conv2d(1, 4, 3), torch.nn.BatchNorm2d(4)).train()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    x = torch.randn(2, 1, 8, 8) * 5 + 3
    with frozen_norm_statistics(net):
        y = net(x)
    assert y.mean(dim=(0, 2, 3)).abs().max() < 1e-5  # normalised with the batch's statistics
    for k, v in net.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert net[1].momentum == 0.1
    net(x)
    assert not torch.equal(net[1].running_mean, before["1.running_mean"])


def test_learning_rate_schedules():
    from astrofeat.train.config import TrainConfig, TrainSection, learning_rate

    const = TrainSection(steps=100, lr=1e-3)
    assert [learning_rate(const, s) for s in (0, 50, 99)] == [1e-3] * 3
    cos = TrainSection(steps=100, lr=1e-3, lr_schedule="cosine", lr_final=1e-5, warmup=10)
    rates = [learning_rate(cos, s) for s in range(100)]
    assert rates[0] == pytest.approx(1e-3 / 11) and rates[9] == pytest.approx(1e-3 * 10 / 11)
    assert rates[10] == pytest.approx(1e-3)
    assert rates[55] == pytest.approx(1e-5 + (1e-3 - 1e-5) * 0.5)  # half way through the cosine
    assert all(a >= b for a, b in zip(rates[10:], rates[11:])) and rates[-1] > 1e-5
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainConfig(train=TrainSection(lr_schedule="step")).check()
    with pytest.raises(ValueError, match="lr_final"):
        TrainConfig(train=TrainSection(lr_final=1.0)).check()


class _Killed(Exception):
    pass


@pytest.mark.parametrize("model,loss", [("hafe-r2d2", "r2d2"), ("lafe", "distill")])
def test_resuming_a_killed_run_gives_the_same_weights(tiny, teacher, tmp_path, model, loss):
    kw = {"teacher": teacher} if loss == "distill" else {"narrow": True}
    kw["train.checkpoint_every"] = 10
    if loss == "distill":  # the cosine schedule with warm-up resumes on the same curve
        kw.update({"train.lr_schedule": "cosine", "train.warmup": 3, "train.lr_final": 1e-5})
    Trainer(config(tiny, model, loss, **kw), tmp_path / "straight").fit()

    def kill(step, terms):
        if step == 12:  # two steps after the checkpoint at 10: they are lost
            raise _Killed

    with pytest.raises(_Killed):
        Trainer(config(tiny, model, loss, **kw), tmp_path / "killed", on_step=kill).fit()
    resumed = Trainer(config(tiny, model, loss, **kw), tmp_path / "killed", resume=True)
    assert resumed.step == 10
    resumed.fit()
    a = load_file(tmp_path / "straight" / "last" / "model.safetensors")
    b = load_file(tmp_path / "killed" / "last" / "model.safetensors")
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6)
    steps = [int(r["step"]) for r in csv.DictReader(open(tmp_path / "killed" / "train.csv"))]
    assert steps == list(range(1, 21)), "the lost steps' log rows are replaced"
    if loss == "distill":
        lrs = [float(r["lr"]) for r in csv.DictReader(open(tmp_path / "killed" / "train.csv"))]
        assert lrs[0] < lrs[2] and lrs[3] > lrs[10] > lrs[-1] > 1e-5, lrs
    sa = load_file(tmp_path / "straight" / "last" / "trainer_state.safetensors")
    sb = load_file(tmp_path / "killed" / "last" / "trainer_state.safetensors")
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k], rtol=0, atol=1e-6)


def test_non_finite_guard_skips_and_logs(tiny, tmp_path):
    cfg = config(tiny, "hafe-r2d2", "r2d2", steps=6, narrow=True, **{"train.max_nonfinite": 3})
    trainer = Trainer(cfg, tmp_path / "run")
    forward = trainer._forward_loss
    snapshots = {}

    def poisoned(batch):
        total, terms = forward(batch)
        snapshots[trainer.step] = {k: v.clone() for k, v in trainer.model.state_dict().items()}
        if trainer.step in (2, 3):
            return total * float("nan"), terms
        return total, terms

    trainer._forward_loss = poisoned
    summary = trainer.fit()
    assert summary["skipped"] == 2 and summary["step"] == 6
    for k, v in snapshots[2].items():  # the two poisoned steps left the weights alone
        assert torch.equal(v, snapshots[4][k])
    assert any(not torch.equal(v, snapshots[5][k]) for k, v in snapshots[4].items())
    events = list(csv.DictReader(open(tmp_path / "run" / "events.csv")))
    assert [int(e["step"]) for e in events] == [3, 4]

    trainer = Trainer(cfg, tmp_path / "run2")
    forward2 = trainer._forward_loss
    trainer._forward_loss = lambda batch: (lambda t: (t[0] * float("inf"), t[1]))(forward2(batch))
    with pytest.raises(RuntimeError, match="3 consecutive non-finite"):
        trainer.fit()


def test_configs_are_strict(tiny, tmp_path):
    with pytest.raises(ConfigError, match="bogus"):
        load_train_config(None, overrides(tiny, **{"train.bogus": 1}))
    with pytest.raises(ConfigError, match="alphaa"):
        load_train_config(None, overrides(tiny, **{"loss.config.alphaa": 0.2}))
    with pytest.raises(ConfigError, match="descriptor_dimm"):
        load_train_config(None, overrides(tiny, **{"model.config.descriptor_dimm": 64}))
    # data.render (ignored while data.datasets is set) holds a tuple field: resume must compare it as saved
    cfg = load_train_config(None, overrides(tiny, **NARROW, **{"loss.config.alpha": 0.3, "data.render.pairs": 2}))
    assert cfg.loss.config["alpha"] == 0.3 and cfg.loss.config["r_neg"] == 19  # defaults filled in
    Trainer(cfg, tmp_path / "run").fit(until=2)
    assert Trainer(cfg, tmp_path / "run", resume=True).step == 2
    changed = load_train_config(None, overrides(tiny, **NARROW, **{"loss.config.alpha": 0.4, "train.steps": 30,
                                                               "data.render.pairs": 2}))
    with pytest.raises(ValueError, match="loss.config.alpha"):
        Trainer(changed, tmp_path / "run", resume=True)
    assert config_differences({"a": {"b": 1, "c": 2}}, {"a": {"b": 1, "c": 3}}) == ["a.c"]


@pytest.mark.parametrize("name", ["hafe_r2d2", "hafe_disk", "r2d2_vgg", "lafe", "lafe_sm"])
def test_shipped_configs_load(name):
    cfg = load_train_config(Path(__file__).resolve().parents[1] / "configs" / f"{name}.yaml")
    cfg.check()
    assert cfg.train.lr == 1e-3
    for body in ("eros", "67p", "churyumov"):
        assert body not in str(cfg.data).lower()


def test_bf16_and_channels_last_run(tiny, tmp_path):
    assert use_bf16("off", torch.device("cpu")) is False and use_bf16("on", torch.device("cpu")) is True
    assert use_bf16("auto", torch.device("cpu")) == cpu_has_bf16_matmul()
    cfg = config(tiny, "hafe-r2d2", "r2d2", steps=2, narrow=True,
                 **{"runtime.bf16": "on", "runtime.channels_last": "true"})
    summary = Trainer(cfg, tmp_path / "run").fit()
    assert summary["skipped"] == 0


def test_resume_refuses_a_teacher_whose_weights_changed(tiny, teacher, tmp_path):
    """The teacher is named by a path (often another run's last/, which moves on when that run
    continues): a resume checks the weights themselves, not the path."""
    import shutil

    from astrofeat.models.registry import build, save_checkpoint

    path = tmp_path / "teacher"
    shutil.copytree(teacher, path)
    Trainer(config(tiny, "lafe", "distill", steps=5, teacher=str(path)), tmp_path / "run").fit()
    original = tmp_path / "original"
    shutil.copytree(path, original)
    torch.manual_seed(1)  # other weights, same architecture, same path
    narrow = {"down": [8, 8, 8, 8, 8], "up": [8, 8, 8], "unet_out": 16, "descriptor_dim": 128}
    save_checkpoint(build("hafe-r2d2", narrow), path, {"notes": "another teacher"})
    with pytest.raises(ValueError, match="teacher .* now has other weights"):
        Trainer(config(tiny, "lafe", "distill", steps=8, teacher=str(path)), tmp_path / "run", resume=True)
    shutil.rmtree(path)
    shutil.copytree(original, path)  # the same weights again: the resume goes on
    resumed = Trainer(config(tiny, "lafe", "distill", steps=8, teacher=str(path)), tmp_path / "run", resume=True)
    assert resumed.step == 5


def test_resume_accepts_a_setting_added_since_at_its_default(tiny, tmp_path):
    """A run saved before a setting existed (session 6's HAFE-DISK run had no distill.bank) resumes when the
    setting holds its default, and is refused when it does not."""
    from astrofeat.config import to_dict
    from astrofeat.train.state import check_resumable

    cfg = config(tiny, "hafe-r2d2", "r2d2", steps=2, narrow=True)
    saved = json.loads(json.dumps(to_dict(cfg), default=str))
    del saved["distill"]["bank"]
    doc = {"config": saved, "world_size": 1}
    check_resumable(doc, tmp_path / "state", cfg, None, 1)
    changed = config(tiny, "hafe-r2d2", "r2d2", steps=2, narrow=True, **{"distill.bank": str(tmp_path)})
    with pytest.raises(ValueError, match="distill.bank"):
        check_resumable(doc, tmp_path / "state", changed, None, 1)
    del saved["train"]["lr"]  # a key the run had but the saved file lost is not a new setting at a default
    cfg_lr = config(tiny, "hafe-r2d2", "r2d2", steps=2, narrow=True, **{"train.lr": 0.5})
    with pytest.raises(ValueError, match="train.lr"):
        check_resumable(doc, tmp_path / "state", cfg_lr, None, 1)


def test_cli_train_and_resume(tiny, tmp_path):
    from typer.testing import CliRunner

    from astrofeat.cli import app

    out = tmp_path / "run"
    args = overrides(tiny, steps=4, **small_loss("r2d2"), **NARROW, **{"train.checkpoint_every": 2})
    cfg_file = tmp_path / "cfg.yaml"
    cfg_file.write_text("name: cli\n")
    runner = CliRunner()
    r = runner.invoke(app, ["train", str(cfg_file), *args, "--out", str(out), "--stop-after", "2"])
    assert r.exit_code == 0, r.output
    assert "step 2/4" in r.output
    r = runner.invoke(app, ["train", str(cfg_file), *args, "--out", str(out)])
    assert r.exit_code != 0 and "--resume" in r.output
    r = runner.invoke(app, ["train", "--resume", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "step 4/4" in r.output


def test_sigterm_to_the_process_group_saves_the_current_step(tiny, tmp_path):
    """Slurm and Ctrl-C signal every process of the group, data-loader workers included: the run
    still finishes its step, saves it and exits cleanly (a dead worker used to make it raise)."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    args = overrides(tiny, steps=400, **small_loss("r2d2"), **NARROW,
                     **{"data.workers": 2, "train.checkpoint_every": 1000, "train.val_every": 1000})
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cfg_file = tmp_path / "cfg.yaml"
    cfg_file.write_text("name: sigterm\n")
    cli = Path(sys.executable).parent / "astrofeat"
    proc = subprocess.Popen([str(cli), "train", str(cfg_file), *args, "--out", str(out)],
                            start_new_session=True, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            rows = list(csv.DictReader(open(out / "train.csv"))) if (out / "train.csv").is_file() else []
            if len(rows) >= 3:
                break
            assert proc.poll() is None, proc.stdout.read().decode()
            time.sleep(0.5)
        else:
            pytest.fail("training made no progress in 240 s")
        os.killpg(proc.pid, signal.SIGTERM)
        output, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, output.decode()[-2000:]
    state = json.loads((out / "last" / "trainer_state.json").read_text())
    logged = max(int(r["step"]) for r in csv.DictReader(open(out / "train.csv")))
    assert 3 <= state["step"] < 400 and state["step"] >= logged


def test_grad_clip_bounds_the_update_gradient_and_logs_the_raw_norm(tiny, tmp_path):
    cfg = config(tiny, "hafe-r2d2", "r2d2", steps=2, narrow=True, **{"train.grad_clip": 1e-3})
    trainer = Trainer(cfg, tmp_path / "run")
    batch = next(iter(trainer._loader()))
    terms = trainer.train_step(batch)
    grads = [p.grad for p in trainer.model.parameters() if p.grad is not None]
    clipped = float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads])))
    assert terms["grad_norm"] > 1e-2, "raw norm logged, not the clipped one"
    assert clipped <= 1e-3 * 1.01
    with pytest.raises(ValueError, match="grad_clip"):
        config(tiny, "hafe-r2d2", "r2d2", narrow=True, **{"train.grad_clip": -1}).check()


def test_keep_every_keeps_the_weights_of_those_steps(tiny, tmp_path):
    cfg = config(tiny, "hafe-r2d2", "r2d2", steps=6, narrow=True,
                 **{"train.keep_every": 3, "train.checkpoint_every": 6})
    Trainer(cfg, tmp_path / "run").fit()
    kept = sorted(p.name for p in (tmp_path / "run" / "steps").iterdir())
    assert kept == ["step_3", "step_6"]
    last = load_file(tmp_path / "run" / "last" / "model.safetensors")
    six = load_file(tmp_path / "run" / "steps" / "step_6" / "model.safetensors")
    three = load_file(tmp_path / "run" / "steps" / "step_3" / "model.safetensors")
    assert all(torch.equal(last[k], six[k]) for k in last)
    assert any(not torch.equal(last[k], three[k]) for k in last)  # step 3's weights, not a copy of the last
    assert not (tmp_path / "run" / "steps" / "step_3" / "trainer_state.safetensors").exists()  # weights only
    with pytest.raises(ValueError, match="keep_every"):
        TrainConfig(train=TrainSection(keep_every=-1)).check()


def test_init_starts_from_a_checkpoint(tiny, tmp_path):
    from astrofeat.models.registry import build, save_checkpoint

    torch.manual_seed(5)
    start = build("hafe-r2d2", {"down": [8, 8, 8, 8, 8], "up": [8, 8, 8], "unet_out": 16, "descriptor_dim": 16})
    save_checkpoint(start, tmp_path / "start")
    trainer = Trainer(config(tiny, "hafe-r2d2", "r2d2", narrow=True, **{"train.init": tmp_path / "start"}),
                      tmp_path / "run")
    for k, v in start.state_dict().items():
        assert torch.equal(trainer.model.state_dict()[k], v), k
    save_checkpoint(build("lafe"), tmp_path / "other")
    with pytest.raises(ValueError, match="train.init"):
        Trainer(config(tiny, "hafe-r2d2", "r2d2", narrow=True, **{"train.init": tmp_path / "other"}), tmp_path / "r2")
    wide = build("hafe-r2d2", {"down": [8, 8, 8, 8, 16], "up": [8, 8, 8], "unet_out": 16, "descriptor_dim": 16})
    save_checkpoint(wide, tmp_path / "wide")
    with pytest.raises(ValueError, match="does not fit model.config"):
        Trainer(config(tiny, "hafe-r2d2", "r2d2", narrow=True, **{"train.init": tmp_path / "wide"}), tmp_path / "r3")


# ------------------------------------------------------------------ teacher bank

CELL_LOSS = {"loss.config.detection_target": "cell", "loss.config.descriptor_target": "peak",
             "loss.config.descriptor_sampling": "bilinear", "loss.config.descriptor_cells": "held",
             "loss.config.descriptor_loss": "infonce",
             "data.augment.student_gain": 1.3, "data.augment.student_noise": 0.01}


def test_teacher_bank_holds_the_teachers_targets_resumes_and_trains(tiny, teacher, tmp_path):
    """The bank stores, for the first N samples of the training stream, the crop the trainer would draw
    and the teacher's cell targets on it; a stopped build resumes; a run trains from it without calling
    the teacher; a bank of another teacher or crop is refused, naming bank.json."""
    from astrofeat.data.torch_datasets import SingleImageSet
    from astrofeat.losses.distill import teacher_cell_targets
    from astrofeat.models.registry import load
    from astrofeat.train.teacher_bank import TeacherBankSet, build_bank

    cfg = config(tiny, "lafe", "distill", steps=4, teacher=teacher, **CELL_LOSS)
    full = tmp_path / "bank"
    assert build_bank(cfg, full, 5, batch=2, progress=False)["done"] == 5
    before = {k: np.load(full / f"{k}.npy").copy() for k in ("image", "cell_max", "cell_index", "cell_des")}
    doc = json.loads((full / "bank.json").read_text())
    (full / "bank.json").write_text(json.dumps({**doc, "done": 2}))  # as if stopped after 2 entries
    with pytest.raises(ValueError, match="2 of 5 entries"):
        TeacherBankSet(full, cfg.data.augment)
    for k in before:
        a = np.load(full / f"{k}.npy", mmap_mode="r+")
        a[2:] = 0
        a.flush()
    assert build_bank(cfg, full, 5, batch=2, progress=False)["done"] == 5  # resumes at entry 2
    for k, a in before.items():
        np.testing.assert_array_equal(np.load(full / f"{k}.npy"), a)
    cut = tmp_path / "cut"
    shutil.copytree(full, cut)
    (cut / "bank.json").write_text(json.dumps({**doc, "done": 3}))  # a long build stopped after 3 entries
    with pytest.raises(ValueError, match="only grows, or is cut to entries already built"):
        build_bank(cfg, cut, 4, progress=False)
    assert build_bank(cfg, cut, 3, progress=False)["done"] == 3  # cut to its 3 built entries
    assert build_bank(cfg, tmp_path / "fresh3", 3, progress=False)["done"] == 3
    assert TeacherBankSet(cut, cfg.data.augment).manifest["size"] == 3 and not list(cut.glob("*.grow"))
    for k, a in before.items():
        np.testing.assert_array_equal(np.load(cut / f"{k}.npy"), np.load(tmp_path / "fresh3" / f"{k}.npy"))
        np.testing.assert_array_equal(np.load(cut / f"{k}.npy"), a[:3])
    other_seed = config(tiny, "lafe", "distill", steps=4, teacher=teacher, **CELL_LOSS, **{"train.seed": 3})
    with pytest.raises(ValueError, match="bank.json.*other settings"):
        build_bank(other_seed, full, 5, progress=False)
    grown = tmp_path / "grown"
    shutil.copytree(full, grown)
    assert build_bank(cfg, grown, 7, batch=2, progress=False)["done"] == 7  # grows: entries 0-4 kept
    assert build_bank(cfg, tmp_path / "fresh7", 7, batch=3, progress=False)["done"] == 7
    for k, a in before.items():
        g = np.load(grown / f"{k}.npy")
        assert g.shape[0] == 7 and not list(grown.glob("*.grow"))
        np.testing.assert_array_equal(g[:5], a)
        np.testing.assert_array_equal(g, np.load(tmp_path / "fresh7" / f"{k}.npy"))
    data = SingleImageSet([str(tiny)], "train", cfg.data.augment, cfg.data.crop, cfg.train.seed, train=True)
    net = load(teacher).eval()
    banked = TeacherBankSet(full, cfg.data.augment, cfg.train.seed)
    for n in range(5):  # entry n of the bank is sample n of the stream
        x = data[n]["teacher"][None]
        with torch.no_grad():
            want = teacher_cell_targets(net(x), 8)
        np.testing.assert_allclose(banked.arrays["image"][n, 0], x[0, 0].numpy(), atol=1e-3)
        np.testing.assert_array_equal(banked.arrays["cell_index"][n], want["cell_index"][0].numpy())
        np.testing.assert_allclose(banked.arrays["cell_max"][n], want["cell_max"][0].numpy(), rtol=1e-6)
        np.testing.assert_allclose(banked.arrays["cell_des"][n], want["cell_des"][0].numpy(), atol=1e-3)
    item = banked[7]
    assert item["student"].shape == item["teacher"].shape == (1, 64, 64)
    assert item["cell_des"].shape == (128, 8, 8) and item["cell_index"].dtype == torch.int64
    again = next(m for m in range(5, 10) if banked._stream(m) == banked._stream(1))  # same entry, next pass
    assert torch.equal(banked[1]["teacher"], banked[again]["teacher"])
    assert not torch.equal(banked[1]["student"], banked[again]["student"])  # new photometry each pass

    run_cfg = config(tiny, "lafe", "distill", steps=4, teacher=teacher, **CELL_LOSS,
                     **{"distill.bank": str(full), "train.val_every": 100})
    trainer = Trainer(run_cfg, tmp_path / "run")
    calls, validating = [], []
    trainer.teacher.register_forward_hook(lambda *a: calls.append(bool(validating)))
    validate = trainer.validate

    def counted_validate():
        validating.append(1)
        try:
            return validate()
        finally:
            validating.clear()

    trainer.validate = counted_validate
    trainer.fit()
    assert trainer.step == 4 and all(calls)  # the teacher ran for validation only, never in a step
    log = (tmp_path / "run" / "train.csv").read_text().splitlines()
    assert len(log) == 5 and all(math.isfinite(float(r.split(",")[1])) for r in log[1:])
    # the student's own photometry is drawn as the bank is read: another one trains from the same bank; a
    # setting the stored crops depend on is refused, naming the file and the setting
    photometry = {**CELL_LOSS, "data.augment.student_gain": 2.0, "data.augment.student_gamma": 1.5}
    Trainer(config(tiny, "lafe", "distill", steps=4, teacher=teacher, **photometry, **{"distill.bank": str(full)}),
            tmp_path / "photometry")
    # the shift-consistency view runs in the loop: its terms are logged
    shifted = Trainer(config(tiny, "lafe", "distill", steps=2, teacher=teacher, **CELL_LOSS,
                             **{"distill.bank": str(full), "train.val_every": 100, "loss.config.presence": "logodds",
                                "loss.config.shift_consistency": 1.0, "loss.config.shift_consistency_px": 3}),
                      tmp_path / "shifted")
    shifted.fit()
    rows = list(csv.DictReader(open(tmp_path / "shifted" / "train.csv")))
    assert len(rows) == 2 and all(float(r["shift_detection"]) > 0 and math.isfinite(float(r["shift_descriptor"]))
                                  for r in rows)  # the tiny bank holds too few peaks for a contrast: 0 there
    with pytest.raises(ValueError, match=r"bank\.json: the bank was built with other data\.augment"):
        Trainer(config(tiny, "lafe", "distill", steps=4, teacher=teacher, **CELL_LOSS,
                       **{"distill.bank": str(full), "data.augment.gain": 1.5}), tmp_path / "other_gain")
    # scale views: a second student forward per step on the crop resized by s in [0.5, 1]
    scaled_cfg = config(tiny, "lafe", "distill", steps=10, teacher=teacher, **CELL_LOSS,
                        **{"distill.bank": str(full), "train.val_every": 100, "loss.config.scale_views": 0.5,
                           "loss.config.presence": "logodds"})
    scaled = Trainer(scaled_cfg, tmp_path / "scaled")
    sizes = []
    scaled.model.register_forward_hook(lambda m, inp, out: sizes.append(tuple(inp[0].shape[-2:])))
    batches = iter(scaled._loader())
    for _ in range(3):
        terms = scaled.train_step(next(batches))
        scaled.step += 1
    assert sizes[0::2] == [(64, 64)] * 3 and all(32 <= h <= 64 and h % 8 == 0 and h == w for h, w in sizes[1::2])
    assert math.isfinite(terms["view_descriptor"]) and math.isfinite(terms["view_detection"])
    assert "view_descriptor" not in list(csv.DictReader(open(tmp_path / "run" / "train.csv")))[0]

    other = config(tiny, "lafe", "distill", steps=4, teacher=teacher, **CELL_LOSS,
                   **{"distill.bank": str(full), "data.crop": 56})
    with pytest.raises(ValueError, match="bank.json.*data.crop"):
        Trainer(other, tmp_path / "run2")
    with pytest.raises(ValueError, match="cell targets"):
        build_bank(config(tiny, "lafe", "distill", steps=4, teacher=teacher), tmp_path / "bad", 2, progress=False)


def test_fine_lafe_distils_from_a_bank_and_from_a_live_teacher(tiny, teacher, tmp_path):
    """LAFE with the stride-4 decoder (model.config.fine): its stride-4 descriptors are read at the bank's
    8x8-cell peaks, with scale views; from a live teacher loss.config.cell=8 names the cells. The decoder's
    zero-initialised place conv learns (the untrained teacher holds too few cells for the InfoNCE term)."""
    from astrofeat.train.teacher_bank import build_bank

    bank = tmp_path / "bank"
    build_bank(config(tiny, "lafe", "distill", steps=4, teacher=teacher, **CELL_LOSS), bank, 3, progress=False)
    fine = {"model.config.stem": "s4dw", "model.config.fine": True, "train.val_every": 100,
            "loss.config.presence": "logodds", "loss.config.location": "odds"}
    for extra in ({"distill.bank": str(bank), "loss.config.scale_views": 0.5}, {"loss.config.cell": 8}):
        run = Trainer(config(tiny, "lafe", "distill", steps=3, teacher=teacher, **CELL_LOSS, **fine, **extra),
                      tmp_path / f"run{len(extra)}")
        assert run.model.stride == 4
        run.fit()
        assert run.step == 3 and float(run.model.fine.place.weight.detach().abs().max()) > 0
        rows = list(csv.DictReader(open(tmp_path / f"run{len(extra)}" / "train.csv")))
        assert len(rows) == 3 and all(math.isfinite(float(r["total"])) for r in rows)


def test_shifted_scale_views_train_and_carry_their_offset(tiny, teacher, tmp_path):
    """loss.config.shift_views: the scale view is translated by whole pixels and the loss is told by how much
    (the view's ``offset`` in grid units, at most n pixels); three steps from a bank train with finite terms."""
    from astrofeat.train.teacher_bank import build_bank

    bank = tmp_path / "bank"
    build_bank(config(tiny, "lafe", "distill", steps=4, teacher=teacher, **CELL_LOSS), bank, 3, progress=False)
    run = Trainer(config(tiny, "lafe", "distill", steps=3, teacher=teacher, **CELL_LOSS,
                         **{"distill.bank": str(bank), "train.val_every": 100, "loss.config.scale_views": 0.5,
                            "loss.config.shift_views": 4}), tmp_path / "run")
    view = run._scale_view(torch.rand(2, 1, 64, 64))
    h, w = view["des"].shape[-2] * 8, view["des"].shape[-1] * 8
    dx, dy = float(view["offset"][0]) * w / 2, float(view["offset"][1]) * h / 2
    assert abs(dx - round(dx)) < 1e-4 and abs(dy - round(dy)) < 1e-4 and max(abs(dx), abs(dy)) <= 4
    run.fit()
    rows = list(csv.DictReader(open(tmp_path / "run" / "train.csv")))
    assert run.step == 3 and all(math.isfinite(float(r["total"])) for r in rows)


def test_stem_transfer_keeps_the_rest_and_learns_the_old_stride4_features(tiny, teacher, tmp_path):
    """`stem-transfer`: the s4-stem LAFE holds the source's stride-8 blocks and heads bit for bit, its
    stem learns the source's stride-4 features from the bank's crops (error falls), and the result is
    a checkpoint that loads with stem s4 and trains from `train.init`."""
    from astrofeat.models.registry import build, load, save_checkpoint
    from astrofeat.train.stem_transfer import stem_transfer_model, transfer_stem
    from astrofeat.train.teacher_bank import build_bank

    bank = tmp_path / "bank"
    build_bank(config(tiny, "lafe", "distill", steps=4, teacher=teacher, **CELL_LOSS), bank, 6, progress=False)
    torch.manual_seed(0)
    source = build("lafe").train()
    with torch.no_grad():  # BN statistics of real crops, as a trained network has
        for _ in range(20):
            source(torch.from_numpy(np.load(bank / "image.npy").astype(np.float32)))
    source.eval()
    new, old = stem_transfer_model(source, stem_channels=16)
    assert new.config.stem == "s4" and len(old) == 1 + new.backbone.first_block
    src = source.state_dict()
    first = new.backbone.first_block
    for k, v in new.state_dict().items():
        if k.startswith("backbone.0."):
            continue
        if k.startswith("backbone."):
            i, rest = k.split(".", 2)[1:]
            k = f"backbone.{int(i) + first}.{rest}"
        assert torch.equal(v, src[k]), k
    log: list = []
    net = transfer_stem(source, bank, steps=120, batch=4, lr=3e-3, stem_channels=16, progress=False, log=log)
    assert log[-1][2] < 0.8 * log[0][2]  # relative feature error falls
    assert all(torch.equal(v, new.state_dict()[k]) for k, v in net.state_dict().items() if not k.startswith("backbone.0."))
    ckpt = save_checkpoint(net, tmp_path / "s4")
    again = load(ckpt)
    x = torch.rand(1, 1, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(again(x)["det"], net(x)["det"])
    assert again.config.stem == "s4" and again.config.stem_channels == 16
    with pytest.raises(ValueError, match="stem differs"):
        stem_transfer_model(net)  # s4 -> s4 replaces nothing
    # s4 -> s4dw: the factored stem replaces the s4 stem, starts from its 6x6 conv and BN, keeps the rest
    dw, old_dw = stem_transfer_model(net, stem_channels=16, stem="s4dw")
    assert dw.config.stem == "s4dw" and len(old_dw) == 1 and dw.backbone.first_block == first
    net_state = net.state_dict()
    for k, v in dw.state_dict().items():
        if not k.startswith("backbone.0.") or k.split(".")[2] in ("0", "1"):
            assert torch.equal(v, net_state[k]), k
    log_dw: list = []
    net_dw = transfer_stem(net, bank, steps=60, batch=4, lr=3e-3, stem_channels=16, progress=False, log=log_dw,
                           stem="s4dw")
    assert log_dw[-1][2] < log_dw[0][2] and net_dw.config.stem == "s4dw"
    run_cfg = config(tiny, "lafe", "distill", steps=2, teacher=teacher, **CELL_LOSS,
                     **{"distill.bank": str(bank), "train.init": str(ckpt), "model.config.stem": "s4",
                        "model.config.stem_channels": 16, "train.val_every": 100})
    trainer = Trainer(run_cfg, tmp_path / "run")
    trainer.fit()
    assert trainer.step == 2
    # distillation keeps the validation M-Score's peak beside best/ (the loss's), and says which step
    peak = json.loads((tmp_path / "run" / "best_mscore" / "model.json").read_text())
    rows = list(csv.DictReader(open(tmp_path / "run" / "val.csv")))
    assert peak["steps"] == int(max(rows, key=lambda r: float(r["m_score"]))["step"])
    assert trainer.best_mscore["value"] == max(float(r["m_score"]) for r in rows)


def test_head_transfer_prunes_the_descriptor_head_and_learns_the_old_descriptors(tiny, teacher, tmp_path):
    """`head-transfer`: the expansion-3 LAFE keeps everything outside the descriptor GIRB bit for bit, its
    hidden channels are the source's most important ones (their expansion rows and depthwise kernels copied),
    the head's cosine to the source's descriptors rises with training, and the checkpoint loads."""
    from astrofeat.models.registry import build, load, save_checkpoint
    from astrofeat.train.head_transfer import channel_importance, head_transfer_model, transfer_head
    from astrofeat.train.teacher_bank import build_bank

    bank = tmp_path / "bank"
    build_bank(config(tiny, "lafe", "distill", steps=4, teacher=teacher, **CELL_LOSS), bank, 6, progress=False)
    torch.manual_seed(0)
    source = build("lafe").train()
    crops = torch.from_numpy(np.load(bank / "image.npy").astype(np.float32))
    with torch.no_grad():  # BN statistics of real crops, as a trained network has
        for _ in range(20):
            source(crops)
    source.eval()
    new, kept = head_transfer_model(source, 3, crops)
    c_in = source.descriptor[0].cfg.in_channels
    assert new.config.desc_expansion == 3 and new.descriptor[0].cfg.expanded_channels == 3 * c_in == len(kept)
    importance = channel_importance(source, crops)
    assert importance[kept].min() >= importance[np.setdiff1d(np.arange(6 * c_in), kept.numpy())].max()
    src = source.state_dict()
    for k, v in new.state_dict().items():
        if not k.startswith("descriptor.0."):
            assert torch.equal(v, src[k]), k
    assert torch.equal(new.descriptor[0].expand[0].weight, src["descriptor.0.expand.0.weight"][kept])
    assert torch.equal(new.descriptor[0].depthwise[0].weight, src["descriptor.0.depthwise.0.weight"][kept])
    assert torch.equal(new.descriptor[0].project[0].weight, src["descriptor.0.project.0.weight"][:, kept])
    # the pruned head is the source's head with the dropped channels' projection columns set to zero
    # (so the BN entries of the kept channels are the right ones)
    dropped = np.setdiff1d(np.arange(6 * c_in), kept.numpy())
    zeroed = copy.deepcopy(source)
    with torch.no_grad():
        zeroed.descriptor[0].project[0].weight[:, dropped] = 0.0
        x = crops[:2]
        assert not new.training
        torch.testing.assert_close(new(x)["des"], zeroed(x)["des"], atol=1e-5, rtol=1e-4)
    with pytest.raises(ValueError, match="expansion must be"):
        head_transfer_model(source, 6, crops)
    with pytest.raises(ValueError, match="expansion must be"):
        head_transfer_model(source, 1, crops)
    with pytest.raises(ValueError, match="eval mode"):
        channel_importance(source.train(), crops)
    source.eval()
    with pytest.raises(ValueError, match="steps must be"):
        transfer_head(source, bank, expansion=3, steps=0, progress=False)
    log: list = []
    net = transfer_head(source, bank, expansion=3, steps=60, batch=4, lr=3e-3, progress=False, log=log)
    assert log[-1][2] > log[0][2]  # mean cosine to the source's descriptors rises
    assert all(torch.equal(v, new.state_dict()[k]) for k, v in net.state_dict().items()
               if not k.startswith("descriptor."))
    again = load(save_checkpoint(net, tmp_path / "e3"))
    x = torch.rand(1, 1, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(again(x)["des"], net(x)["des"])
    assert again.config.desc_expansion == 3
    # --unblur: a filtered source's head folded into one without the filter, at the source's own expansion
    trained = load("lafe")  # trained: a random network's descriptors are nearly one constant vector
    if trained.config.fine:  # the stride-4 decoder's residual sits on the head's raw map: not transferable
        with pytest.raises(ValueError, match="stride-4 decoder"):
            head_transfer_model(trained.eval(), 3, crops, unblur=True)
        state = {k: v for k, v in trained.state_dict().items() if not k.startswith("fine.")}
        trained = build("lafe", replace(trained.config, fine=False))
        trained.load_state_dict(state)
    shipped = build("lafe", replace(trained.config, desc_blur=0.0)).eval()  # the same weights without a filter
    shipped.load_state_dict(trained.state_dict())
    blurred = build("lafe", replace(trained.config, desc_blur=0.125)).eval()
    blurred.load_state_dict(trained.state_dict())
    with pytest.raises(ValueError, match="no descriptor filter"):
        head_transfer_model(shipped, 3, crops, unblur=True)
    log = []
    folded = transfer_head(blurred, bank, expansion=3, steps=60, batch=4, lr=3e-3, progress=False, log=log,
                           unblur=True)
    assert folded.config.desc_blur == 0.0 and folded.config.desc_expansion == 3 and log[-1][2] > log[0][2]
    with torch.no_grad():
        want = blurred(crops[:2])["des"]
        cos_folded = (folded(crops[:2])["des"] * want).sum(1).mean()
        cos_plain = (shipped(crops[:2])["des"] * want).sum(1).mean()
    assert cos_folded > cos_plain  # nearer the filtered map than the unfiltered head it started from


def test_a_det_block_starts_as_the_identity_from_a_lafe_without_one(tiny, teacher, tmp_path):
    """det_head=girb from a conv-head LAFE: the start computes the same maps, events.csv says which
    tensors started fresh, and a start that lacks anything else is still refused."""
    from astrofeat.models.registry import build, save_checkpoint

    torch.manual_seed(0)
    start = build("lafe").eval()
    ckpt = save_checkpoint(start, tmp_path / "conv_head")
    cfg = config(tiny, "lafe", "distill", steps=1, teacher=teacher, **CELL_LOSS,
                 **{"train.init": str(ckpt), "model.config.det_head": "girb", "train.val_every": 100})
    trainer = Trainer(cfg, tmp_path / "run")
    net = trainer.model.eval()
    x = torch.rand(1, 1, 64, 64)
    with torch.no_grad():
        a, b = start(x), net(x)
    assert isinstance(net.det_block, torch.nn.Module) and sum(p.numel() for p in net.det_block.parameters()) > 0
    torch.testing.assert_close(a["det"], b["det"], rtol=0, atol=0)
    torch.testing.assert_close(a["des"], b["des"], rtol=0, atol=0)
    trainer.fit()
    assert "det_block. start fresh" in (tmp_path / "run" / "events.csv").read_text()
    other = config(tiny, "lafe", "distill", steps=1, teacher=teacher, **CELL_LOSS,
                   **{"train.init": str(ckpt), "model.config.desc_se": True})
    with pytest.raises(ValueError, match="does not fit model.config"):
        Trainer(other, tmp_path / "run2")


def test_head_kernel1_sums_the_depthwise_taps():
    """tools/head_kernel1.py: every weight copied, each 3x3 depthwise filter replaced by its taps' sum, so on a
    uniform image (uniform features away from the border) the pointwise head gives the 3x3 head's descriptors."""
    import importlib.util

    from astrofeat.models.registry import build

    spec = importlib.util.spec_from_file_location("head_kernel1", Path(__file__).parents[1] / "tools" / "head_kernel1.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    torch.manual_seed(3)
    source = build("lafe", overrides=["stem=s4dw"]).eval()
    new = tool.kernel1_model(source)
    assert new.config.desc_kernel == 1
    src = source.state_dict()
    for k, v in new.state_dict().items():
        want = src[k].sum(dim=(2, 3), keepdim=True) if k == "descriptor.0.depthwise.0.weight" else src[k]
        assert torch.equal(v, want), k
    x = torch.full((1, 1, 256, 256), 0.4)
    with torch.no_grad():
        a, b = source(x)["des"], new(x)["des"]
    torch.testing.assert_close(b[..., 12:20, 12:20], a[..., 12:20, 12:20], atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="k x k"):
        tool.kernel1_model(new)


def test_scale_match_tool_scores_a_resized_copy():
    """tools/scale_match.py: at scale 1 every RootSIFT feature matches itself; at 0.5 fewer do, and the
    matches it counts correct lie within 5 px once mapped back to the full image."""
    import importlib.util

    import astrofeat
    from astrofeat.io import read_image

    spec = importlib.util.spec_from_file_location("scale_match", Path(__file__).parents[1] / "tools" / "scale_match.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    moon = Path(astrofeat.__file__).parent / "resources" / "moon.png"
    image = read_image(moon).astype(np.float32)[:256, :256] / 255.0
    ex = astrofeat.extractor("rootsift", pyramid=False)
    same, rep_same = tool.scale_scores(ex, [image], 1.0)
    half, rep_half = tool.scale_scores(ex, [image], 0.5)
    assert same == pytest.approx(1.0) and rep_same == pytest.approx(1.0)
    assert 0.0 < half < same and 0.0 < rep_half < 1.0


def test_descriptor_only_fine_tuning_holds_the_detections_near_the_start(tiny, tmp_path):
    """loss.config.reinforce_weight=0 + anchor_weight: the InfoNCE term trains, the frozen start's
    detection maps anchor the run (docs/losses.md), and the anchor needs train.init."""
    from astrofeat.models.registry import build, save_checkpoint

    narrow = {"down": [8, 8, 8, 8, 8], "up": [8, 8, 8], "descriptor_dim": 16}
    torch.manual_seed(3)
    save_checkpoint(build("hafe-disk", narrow), tmp_path / "start")
    extra = {**{f"model.config.{k}": str(v).replace(" ", "") for k, v in narrow.items()},
             "loss.config.nce_weight": 1.0, "loss.config.reinforce_weight": 0.0, "loss.config.anchor_weight": 100.0}
    with pytest.raises(ValueError, match="set train.init"):
        Trainer(config(tiny, "hafe-disk", "disk", steps=4, **extra), tmp_path / "r0")
    trainer = Trainer(config(tiny, "hafe-disk", "disk", steps=4, **extra, **{"train.init": tmp_path / "start"}),
                      tmp_path / "run")
    trainer.fit()
    rows = list(csv.DictReader(open(tmp_path / "run" / "train.csv")))
    assert len(rows) == 4 and float(rows[0]["anchor"]) == 0.0  # step 1: the network is its start
    assert all(float(r["nce"]) > 0 for r in rows) and float(rows[-1]["anchor"]) > 0
    torch.manual_seed(3)
    start = build("hafe-disk", narrow)
    for k, v in start.state_dict().items():
        assert torch.equal(trainer.reference.state_dict()[k], v), k  # frozen: still the start
        assert not trainer.reference.state_dict(keep_vars=True)[k].requires_grad
    # a resume refuses a start whose weights changed since (the anchor would move)
    torch.manual_seed(4)
    save_checkpoint(build("hafe-disk", narrow), tmp_path / "start")
    cfg = config(tiny, "hafe-disk", "disk", steps=6, **extra, **{"train.init": tmp_path / "start"})
    with pytest.raises(ValueError, match="other weights than the run's detection anchor"):
        Trainer(cfg, tmp_path / "run", resume=True)


@pytest.mark.parametrize("name", ["hafe_disk_nce", "hafe_disk_hard", "hafe_disk_crop224", "hafe_disk_crop224_hard"])
def test_light_fine_tuning_config_loads_and_starts_from_a_committed_checkpoint(name):
    root = Path(__file__).resolve().parents[1]
    cfg = load_train_config(root / "configs" / f"{name}.yaml")
    cfg.check()
    assert cfg.loss.config["nce_weight"] > 0 and cfg.loss.config["anchor_weight"] > 0
    assert (root / cfg.train.init / "model.safetensors").is_file()  # a path, not a shipped name that moves on
    for body in ("eros", "67p", "churyumov"):
        assert body not in str(cfg.data).lower()


def test_pair_bank_stores_where_the_peaks_land_and_trains_the_pair_term(tiny, teacher, tmp_path):
    """A pair bank (distill-bank --pairs) holds, for sample n of the HAFE pair stream, image 1 and 2 of the
    crop, the teacher's cell targets on image 1 and the flow at each cell's peak; a run with
    loss.config.pair_weight runs the student on both images in one batch and logs the pair term."""
    from astrofeat.data.torch_datasets import PairTrainingSet
    from astrofeat.losses.distill import teacher_cell_targets
    from astrofeat.models.registry import load
    from astrofeat.train.teacher_bank import TeacherBankSet, build_bank

    cfg = config(tiny, "lafe", "distill", steps=4, teacher=teacher, **CELL_LOSS)
    bank = tmp_path / "pairs"
    doc = build_bank(cfg, bank, 3, batch=2, progress=False, pairs=True)
    assert doc["done"] == 3 and doc["pairs"] is True
    data = PairTrainingSet([str(tiny)], "train", cfg.data.augment, cfg.data.crop, cfg.train.seed,
                           cfg.data.homography_pairs, cfg.data.hard_light_repeat)
    net = load(teacher).eval()
    banked = TeacherBankSet(bank, cfg.data.augment, cfg.train.seed)
    for n in range(3):
        s = data[n]
        with torch.no_grad():
            want = teacher_cell_targets(net(s["image1"][None]), 8)
        np.testing.assert_allclose(banked.arrays["image2"][n, 0], s["image2"][0].numpy(), atol=1e-3)
        np.testing.assert_array_equal(banked.arrays["cell_index"][n], want["cell_index"][0].numpy())
        idx = want["cell_index"][0, 0].numpy()
        flow = banked.arrays["cell_flow"][n]
        for r, c in ((0, 0), (3, 5), (7, 7)):  # the flow of the peak's pixel, NaN kept
            y, x = 8 * r + idx[r, c] // 8, 8 * c + idx[r, c] % 8
            np.testing.assert_array_equal(flow[:, r, c], s["aflow"][y, x].numpy())
    item = banked[4]
    assert item["student2"].shape == (1, 64, 64) and item["cell_flow"].shape == (2, 8, 8)
    with pytest.raises(ValueError, match="bank.json.*other settings"):
        build_bank(cfg, bank, 3, progress=False)  # a single-image build into a pair bank
    with pytest.raises(ValueError, match="bank.json.*other settings"):
        build_bank(cfg, bank, 3, progress=False, pairs=True, pair_scale=2.0)  # another scale range
    with pytest.raises(ValueError, match="pair-scale"):
        build_bank(cfg, tmp_path / "nope", 3, progress=False, pair_scale=2.0)
    scaled = build_bank(cfg, tmp_path / "scaled", 2, progress=False, pairs=True, pair_scale=2.0)
    assert scaled["pair_scale"] == 2.0 and "pair_scale" not in doc

    run_cfg = config(tiny, "lafe", "distill", steps=2, teacher=teacher, **CELL_LOSS,
                     **{"distill.bank": str(bank), "train.val_every": 100, "loss.config.pair_weight": 1.0})
    trainer = Trainer(run_cfg, tmp_path / "run")
    sizes = []
    trainer.model.register_forward_hook(lambda m, inp, out: sizes.append(tuple(inp[0].shape)))
    terms = trainer.train_step(next(iter(trainer._loader())))
    assert sizes == [(2 * run_cfg.train.batch, 1, 64, 64)] and math.isfinite(terms["pair_descriptor"])
    single = tmp_path / "single"
    build_bank(cfg, single, 2, progress=False)
    with pytest.raises(ValueError, match="pair_weight.*--pairs"):
        Trainer(config(tiny, "lafe", "distill", steps=2, teacher=teacher, **CELL_LOSS,
                       **{"distill.bank": str(single), "loss.config.pair_weight": 1.0}), tmp_path / "run2")


def test_pair_term_is_the_descriptor_term_when_image_2_is_image_1():
    """With image 2 = image 1 (the same student outputs) and the flow at the peaks themselves, the pair term
    equals the main descriptor term; peaks without a correspondence (NaN, outside) leave the contrast."""
    from astrofeat.losses.distill import DistillLoss, DistillLossConfig, infonce_per_image, peak_grid, sample_at_peaks

    torch.manual_seed(0)
    cfg = DistillLossConfig(detection_target="cell", descriptor_target="peak", descriptor_sampling="bilinear",
                            descriptor_cells="held", descriptor_loss="infonce", pair_weight=1.0)
    b, h, w = 2, 4, 5
    des = torch.nn.functional.normalize(torch.randn(b, 16, h, w), dim=1)
    det = torch.rand(b, 1, 8 * h, 8 * w)
    teacher = {"cell_max": torch.rand(b, 1, h, w) * 0.5 + 0.5, "cell_index": torch.randint(0, 64, (b, 1, h, w)),
               "cell_des": torch.nn.functional.normalize(torch.randn(b, 16, h, w), dim=1)}
    grid = peak_grid(teacher["cell_index"], 8)  # [-1, 1] -> pixels
    flow = torch.stack([(grid[..., 0] + 1) * 8 * w / 2 - 0.5, (grid[..., 1] + 1) * 8 * h / 2 - 0.5], dim=1)
    loss = DistillLoss(cfg)
    _, terms = loss({"des": des, "det": det}, teacher, pair={"des": des, "det": det, "flow": flow})
    assert terms["pair_descriptor"] == pytest.approx(terms["descriptor"], rel=1e-5)
    held = teacher["cell_max"] >= 0.5
    for r, c, value in ((0, 0, float("nan")), (1, 1, 8 * w + 3.0)):  # no correspondence; outside image 2
        moved = flow.clone()
        moved[0, 0, r, c] = value
        _, fewer = loss({"des": des, "det": det}, teacher, pair={"des": des, "det": det, "flow": moved})
        keep = held.clone()
        keep[0, 0, r, c] = False
        want = infonce_per_image(sample_at_peaks(des, teacher["cell_index"], 8), teacher["cell_des"], keep, 0.1)
        assert fewer["pair_descriptor"] == pytest.approx(float(want), rel=1e-5)
        assert fewer["pair_descriptor"] != pytest.approx(terms["descriptor"], rel=1e-4)
    with pytest.raises(ValueError, match="pair_weight"):
        DistillLossConfig(pair_weight=1.0)


def test_pair_target_student_and_the_pair_detection_term():
    """``pair_target='student'`` contrasts image 2 with the student's own image-1 descriptors at the peaks,
    ``'both'`` adds the teacher's term; ``pair_detection`` is zero where image 2's 3x3-max detection at the
    flow equals the teacher's peak value, and the mean squared log-odds gap over the used cells otherwise."""
    from astrofeat.losses.distill import (DistillLoss, DistillLossConfig, infonce_per_image, log_odds, peak_grid,
                                          sample_at_peaks)

    torch.manual_seed(1)
    base = dict(detection_target="cell", descriptor_target="peak", descriptor_sampling="bilinear",
                descriptor_cells="held", descriptor_loss="infonce", pair_weight=1.0)
    b, h, w = 2, 4, 5
    des = torch.nn.functional.normalize(torch.randn(b, 16, h, w), dim=1)
    des2 = torch.nn.functional.normalize(torch.randn(b, 16, h, w), dim=1)
    teacher = {"cell_max": torch.rand(b, 1, h, w) * 0.4 + 0.55, "cell_index": torch.randint(0, 64, (b, 1, h, w)),
               "cell_des": torch.nn.functional.normalize(torch.randn(b, 16, h, w), dim=1)}
    grid = peak_grid(teacher["cell_index"], 8)
    flow = torch.stack([(grid[..., 0] + 1) * 8 * w / 2 - 0.5, (grid[..., 1] + 1) * 8 * h / 2 - 0.5], dim=1)
    # image 2's detection: constant per cell at a known value, so the 3x3 maximum at any peak of that cell
    # away from the cell's edge is that value; peaks on an edge may see a neighbour: take all cells equal
    value = 0.3
    det2 = torch.full((b, 1, 8 * h, 8 * w), value)
    det = torch.rand(b, 1, 8 * h, 8 * w)
    held = teacher["cell_max"] >= 0.5
    mine = sample_at_peaks(des, teacher["cell_index"], 8)
    at_2 = sample_at_peaks(des2, teacher["cell_index"], 8)
    terms = {}
    for target in ("teacher", "student", "both"):
        loss = DistillLoss(DistillLossConfig(**base, pair_target=target, pair_detection=True))
        _, terms[target] = loss({"des": des, "det": det}, teacher, pair={"des": des2, "det": det2, "flow": flow})
    want_t = float(infonce_per_image(at_2, teacher["cell_des"], held, 0.1))
    want_s = float(infonce_per_image(at_2, mine, held, 0.1))
    assert terms["teacher"]["pair_descriptor"] == pytest.approx(want_t, rel=1e-5)
    assert terms["student"]["pair_descriptor"] == pytest.approx(want_s, rel=1e-5)
    assert terms["both"]["pair_descriptor"] == pytest.approx(want_t + want_s, rel=1e-5)
    gap = (log_odds(torch.tensor(value)) - log_odds(teacher["cell_max"][held])).pow(2).mean()
    assert terms["student"]["pair_detection"] == pytest.approx(float(gap), rel=1e-5)
    # the detection term enters the total only when asked
    off = DistillLoss(DistillLossConfig(**base, pair_target="student"))
    on = DistillLoss(DistillLossConfig(**base, pair_target="student", pair_detection=True))
    t_off, _ = off({"des": des, "det": det}, teacher, pair={"des": des2, "det": det2, "flow": flow})
    t_on, _ = on({"des": des, "det": det}, teacher, pair={"des": des2, "det": det2, "flow": flow})
    assert float((t_on - t_off).detach()) == pytest.approx(2.0 * float(gap), rel=1e-4)  # w2 = 0: weight 2 exp(0)
    # image 2 detecting exactly the teacher's peak value there: no detection gap
    flat = {**teacher, "cell_max": torch.full((b, 1, h, w), 0.8)}
    _, same = on({"des": des, "det": det}, flat, pair={"des": des2, "det": torch.full_like(det2, 0.8), "flow": flow})
    assert same["pair_detection"] == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="pair_target"):
        DistillLossConfig(**base, pair_target="other")


def test_shift_consistency_is_zero_for_an_equivariant_map_and_reads_the_moved_peaks():
    """A view whose maps are the original's translated by (dx, dy) = one whole cell gives no detection gap, and its
    descriptor term is the main InfoNCE over the held peaks that stay inside; another view has a gap; the
    term enters the total with its weight."""
    from astrofeat.losses.distill import DistillLoss, DistillLossConfig, infonce_per_image, sample_at_peaks

    torch.manual_seed(2)
    base = dict(detection_target="cell", descriptor_target="peak", descriptor_sampling="bilinear",
                descriptor_cells="held", descriptor_loss="infonce", shift_consistency=1.0)
    b, h, w = 2, 5, 6
    des = torch.nn.functional.normalize(torch.randn(b, 16, h, w), dim=1)
    det = torch.rand(b, 1, 8 * h, 8 * w) * 0.9 + 0.05
    teacher = {"cell_max": torch.rand(b, 1, h, w) * 0.4 + 0.55, "cell_index": torch.randint(0, 64, (b, 1, h, w)),
               "cell_des": torch.nn.functional.normalize(torch.randn(b, 16, h, w), dim=1)}
    teacher["cell_max"][:, :, h - 2:] = 0.1  # held peaks away from the bottom and right edges, where a moved
    teacher["cell_max"][:, :, :, w - 2:] = 0.1  # bilinear read would meet the replicated edge
    pad = torch.nn.functional.pad  # the maps moved one cell right and down, edges replicated (as shift_image does)
    moved = {"des": pad(des, (1, 0, 1, 0), mode="replicate")[..., :h, :w],
             "det": pad(det, (8, 0, 8, 0), mode="replicate")[..., : 8 * h, : 8 * w], "dx": 8, "dy": 8}
    loss = DistillLoss(DistillLossConfig(**base, shift_consistency_px=8))
    total, terms = loss({"des": des, "det": det}, teacher, shift=moved)
    assert terms["shift_detection"] == pytest.approx(0.0, abs=1e-9)
    inside = torch.zeros(b, 1, h, w, dtype=torch.bool)
    inside[:, :, : h - 1, : w - 1] = True  # peaks moved one cell right and down stay in the map
    held = teacher["cell_max"] >= 0.5
    want = infonce_per_image(sample_at_peaks(des, teacher["cell_index"], 8), teacher["cell_des"], held & inside, 0.1)
    assert terms["shift_descriptor"] == pytest.approx(float(want), rel=1e-5)
    other = {**moved, "det": torch.rand_like(det)}
    _, gap = loss({"des": des, "det": det}, teacher, shift=other)
    assert gap["shift_detection"] > 0.1
    plain, _ = DistillLoss(DistillLossConfig(**{**base, "shift_consistency": 0.0}))({"des": des, "det": det}, teacher,
                                                                                    shift=moved)
    assert float((total - plain).detach()) == pytest.approx(float(want), rel=1e-4)  # w1 = 0: weight exp(0); gap 0
    # the trainer's translation (astrofeat.train.loop.shift_image) at an uneven (dx, dy): no gap; the axes swapped: a gap
    from astrofeat.train.loop import shift_image

    seven = DistillLoss(DistillLossConfig(**base))
    for (dx, dy), zero in (((3, -5), True), ((-5, 3), False)):
        view = {"des": des, "det": shift_image(det, 3, -5), "dx": dx, "dy": dy}
        _, t = seven({"des": des, "det": det}, teacher, shift=view)
        assert (t["shift_detection"] == pytest.approx(0.0, abs=1e-9)) == zero
    # the descriptors are read at the peaks moved along x only: a map moved one cell right matches, one moved down not
    mine = infonce_per_image(sample_at_peaks(des, teacher["cell_index"], 8), teacher["cell_des"], held, 0.1)
    right = {"des": pad(des, (1, 0, 0, 0), mode="replicate")[..., :w], "det": det, "dx": 8, "dy": 0}
    down = {"des": pad(des, (0, 0, 1, 0), mode="replicate")[..., :h, :], "det": det, "dx": 8, "dy": 0}
    a = loss({"des": des, "det": det}, teacher, shift=right)[1]["shift_descriptor"]
    b = loss({"des": des, "det": det}, teacher, shift=down)[1]["shift_descriptor"]
    assert a == pytest.approx(float(mine), rel=1e-5) and b != pytest.approx(float(mine), rel=1e-3)
    with pytest.raises(ValueError, match="shift_consistency_px"):
        seven({"des": des, "det": det}, teacher, shift={**moved, "dx": 9})


def test_shift_dense_term_is_zero_for_a_translated_descriptor_map_only_where_cells_are_held():
    """``shift_dense``: a view whose descriptor map is the original's moved by one cell gives no dense gap; a
    different map gives one, counted in the held cells only and weighted into the total; the option needs the
    shift term."""
    from astrofeat.losses.distill import DistillLoss, DistillLossConfig

    torch.manual_seed(3)
    base = dict(detection_target="cell", descriptor_target="peak", descriptor_sampling="bilinear",
                descriptor_cells="held", descriptor_loss="infonce", shift_consistency=1.0, shift_consistency_px=8)
    b, h, w = 2, 6, 7
    des = torch.nn.functional.normalize(torch.randn(b, 16, h, w), dim=1)
    det = torch.rand(b, 1, 8 * h, 8 * w) * 0.9 + 0.05
    teacher = {"cell_max": torch.rand(b, 1, h, w) * 0.4 + 0.55, "cell_index": torch.randint(0, 64, (b, 1, h, w)),
               "cell_des": torch.nn.functional.normalize(torch.randn(b, 16, h, w), dim=1)}
    teacher["cell_max"][:, :, h - 2:] = 0.1  # held cells away from the bottom and right edges, where the map moved
    teacher["cell_max"][:, :, :, w - 2:] = 0.1  # by a whole cell has lost the original's last cell
    pad = torch.nn.functional.pad
    moved = {"des": pad(des, (1, 0, 1, 0), mode="replicate")[..., :h, :w],
             "det": pad(det, (8, 0, 8, 0), mode="replicate")[..., : 8 * h, : 8 * w], "dx": 8, "dy": 8}
    dense = DistillLoss(DistillLossConfig(**base, shift_dense=2.0, shift_dense_step=2))
    total, terms = dense({"des": des, "det": det}, teacher, shift=moved)
    assert terms["shift_dense"] == pytest.approx(0.0, abs=1e-5)
    other = {**moved, "des": torch.nn.functional.normalize(torch.randn_like(des), dim=1)}
    total2, t2 = dense({"des": des, "det": det}, teacher, shift=other)
    plain2, p2 = DistillLoss(DistillLossConfig(**base))({"des": des, "det": det}, teacher, shift=other)
    assert t2["shift_dense"] > 0.3
    assert float((total2 - plain2).detach()) == pytest.approx(2.0 * t2["shift_dense"], rel=1e-4)  # w1 = 0
    none = {**teacher, "cell_max": torch.full_like(teacher["cell_max"], 0.1)}  # no held cell: nothing to compare
    assert dense({"des": des, "det": det}, none, shift=other)[1]["shift_dense"] == 0.0
    with pytest.raises(ValueError, match="shift_dense"):
        DistillLossConfig(**{**base, "shift_consistency": 0.0}, shift_dense=1.0)
    with pytest.raises(ValueError, match="shift_consistency"):
        DistillLossConfig(**{**base, "shift_consistency": -1.0})
