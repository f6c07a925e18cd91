"""The weights that ship in src/astrofeat/weights/: each loads by name (hash checked, no code run), has a
model card with its provenance, was trained on the synthetic world only, and extracts features."""
from __future__ import annotations

import json

import numpy as np

import pytest
import torch

import astrofeat
from astrofeat.io import read_image
from astrofeat.demo import shipped_models
from astrofeat.models.registry import SHIPPED_DIR

RESOURCES = SHIPPED_DIR.parent / "resources"

#: the networks issue 8 requires to ship; others found in the folder are checked the same way
REQUIRED = ("hafe-r2d2", "hafe-disk", "lafe", "lafe-sm")
#: the synthetic world and the development shapes; never the evaluation bodies Eros or 67P
TRAINING_BODIES = {"procedural", "bennu", "itokawa", "kw4alpha", "psyche"}


def test_required_weights_ship():
    assert set(REQUIRED) <= set(shipped_models()), f"shipped: {shipped_models()}"


@pytest.mark.parametrize("name", sorted(set(REQUIRED) | set(shipped_models())))
def test_shipped_checkpoint_card_and_features(name):
    torch.set_num_threads(1)
    d = SHIPPED_DIR / name
    meta = json.loads((d / "model.json").read_text())
    assert meta["architecture"] == name and meta["steps"] > 0
    card = (d / "README.md").read_text()
    for needed in ("## Training", "steps", "batch", "wall time", "hardware", "astrofeat render"):
        assert needed in card, f"{d / 'README.md'} lacks {needed!r}"
    bodies = {c.split("--body ")[1].split()[0].lower() for c in meta["data"]["render_commands"]}
    assert "procedural" in bodies and bodies <= TRAINING_BODIES, f"{name} trained on {bodies}"
    model = astrofeat.load(name)
    assert not model.training
    image = read_image(RESOURCES / "moon.png")[:192, :256]  # real cratered texture, not noise
    feats = astrofeat.extractor(name, pyramid=False).extract(image)
    assert len(feats.keypoints) > 0 and feats.descriptors.shape[1] == model.descriptor_dim
    assert np.allclose(np.linalg.norm(feats.descriptors, axis=1), 1.0, atol=1e-3)


def test_info_describes_the_shipped_network_not_the_registry_default() -> None:
    """`astrofeat info --model lafe` prints the shipped weights' config and size (session 9's lafe has
    the stride-4 stem, which the registry's default lafe has not)."""
    from astrofeat.models.commands import model_lines
    from astrofeat.models.profile import count_parameters
    from astrofeat.models.registry import load

    lines = model_lines("lafe")
    shipped = load("lafe")
    assert f"'stem': '{shipped.config.stem}'" in lines[1] and "of the shipped weights" in lines[1]
    assert lines[2] == f"parameters: {count_parameters(shipped):,}"
