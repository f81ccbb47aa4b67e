"""``evaluation.policies.load_actor``: the actor an evaluation unit rolls out, from a checkpoint and the protocol config."""
from __future__ import annotations

import sys
from pathlib import Path

import torch

from dnact_rl import keys as K
from dnact_rl.agent import PointDrawEnsemble
from dnact_rl.config import make_config
from dnact_rl.evaluation.policies import SeededPolicy, load_actor, private_generators

TESTS = Path(__file__).resolve().parents[1]


def test_point_draws_wrap_the_checkpoint_actor_and_keep_its_sampler_seedable(tmp_path):
    sys.path.insert(0, str(TESTS))
    from test_train import synthetic_dataset

    from dnact_rl.modules.voxel_unet3d import VoxelUNet3D
    from dnact_rl.train import train_policy

    cfg = make_config("smoke", **{"train.iterations": 2, "train.checkpoint_every": 2, "train.buffer_storage": "memory"})
    checkpoint = train_policy(cfg, synthetic_dataset(cfg), tmp_path, encoder=VoxelUNet3D(cfg.encoder), progress=False).checkpoint
    plain = load_actor(checkpoint, cfg)
    assert not isinstance(plain, PointDrawEnsemble)
    ensemble = load_actor(checkpoint, cfg.replace(**{"eval.point_draws": 3}))
    assert isinstance(ensemble, PointDrawEnsemble) and ensemble.draws == 3
    assert len(private_generators(ensemble)) == len(private_generators(plain)) == 1  # SeededPolicy reseeds it per episode
    assert isinstance(SeededPolicy(ensemble, []), SeededPolicy)
    data = synthetic_dataset(cfg)
    obs = data[0].select(*[k for k in plain.in_keys if k in data.keys()])
    with torch.no_grad():
        out = ensemble(obs.clone())
    assert out[K.ACTION].shape == (9,)
