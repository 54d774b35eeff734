"""The policy file: ``save_policy`` / ``load_policy``.

File (``save_policy``/``load_policy``): ``torch.save`` of {"state_dict": tensors, "meta": the
metadata as a JSON string} with the zipfile format, so torch 1.13 and 2.x read it; loaded with
``weights_only=True`` where the torch version has it (torch 1.13's weights-only unpickler reads
no floats, hence the string; files with a metadata dict, written before, load on torch >= 2.0).
``scripts/check_policy_old_torch.py`` compares the actions under another torch.
"""
import json
import os

import numpy as np
import torch

from .policy_network import NETWORK_SCHEMA_DEFAULTS, ActorCritic, Policy, PolicyError, _jsonable
from .policy_observation import CODE_VERSION, observation_size


def save_policy(policy, path, extra_meta=None):
    """Write ``policy`` to ``path`` (tensors + JSON-like metadata, zipfile format)."""
    meta = dict(policy.meta)
    meta.pop("path", None)
    if extra_meta:
        meta.update(_jsonable(extra_meta))
    state = {k: v.detach().cpu().clone() for k, v in policy.model.state_dict().items()}
    d = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(d):
        os.makedirs(d)
    # The metadata as one JSON string: torch 1.13's weights-only unpickler reads no floats (its
    # BINFLOAT opcode came in torch 2.0), and a string it reads (load_policy takes both forms).
    torch.save({"state_dict": state, "meta": json.dumps(_jsonable(meta), sort_keys=True)}, path,
               _use_new_zipfile_serialization=True)


def _torch_load(path):
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except TypeError:  # torch older than 1.13: no weights_only
        return torch.load(path, map_location="cpu")


def load_policy(path, expect_obs_size=None):
    """Read a policy file; ``PolicyError`` naming the file for a missing, corrupt or mismatched one."""
    path = os.fspath(path)
    fix = "retrain it with scripts/train_policy.py (docs/policy.md) or point the policy_path setting at a valid file"
    if not os.path.isfile(path):
        raise PolicyError("policy file %s does not exist; %s" % (path, fix))
    try:
        data = _torch_load(path)
    except Exception as exc:  # a corrupt zip, a pickle weights_only refuses, ...
        raise PolicyError("policy file %s cannot be read (%s: %s); %s" % (path, type(exc).__name__, exc, fix))
    if not isinstance(data, dict) or "state_dict" not in data or "meta" not in data:
        raise PolicyError("policy file %s does not hold a policy (state_dict + meta); %s" % (path, fix))
    meta = data["meta"]
    if isinstance(meta, str):  # files written since the metadata became a JSON string
        try:
            meta = json.loads(meta)
        except ValueError as exc:
            raise PolicyError("policy file %s: its metadata is not valid JSON (%s); %s" % (path, exc, fix))
    try:
        obs_cfg = meta["observation"]
        size = int(meta["obs_size"])
        version = int(meta.get("code_version", -1))
    except (KeyError, TypeError, ValueError) as exc:
        raise PolicyError("policy file %s has incomplete metadata (%s); %s" % (path, exc, fix))
    if version != CODE_VERSION:
        raise PolicyError("policy file %s was made for observation layout version %d, this code has %d; %s"
                          % (path, version, CODE_VERSION, fix))
    if size != observation_size(obs_cfg["history_steps"]):
        raise PolicyError("policy file %s: obs_size %d does not match its history_steps %r; %s"
                          % (path, size, obs_cfg["history_steps"], fix))
    if expect_obs_size is not None and size != int(expect_obs_size):
        raise PolicyError("policy file %s expects observations of size %d, the controller builds %d; %s"
                          % (path, size, int(expect_obs_size), fix))
    net = dict(NETWORK_SCHEMA_DEFAULTS, **meta.get("network", {}))
    model = ActorCritic(size, int(meta.get("act_size", 6)), net["hidden"], net["log_std_init"])
    try:
        model.load_state_dict(data["state_dict"])
    except (RuntimeError, KeyError, TypeError) as exc:
        raise PolicyError("policy file %s: its weights do not fit the network its metadata describes (%s); %s"
                          % (path, str(exc).splitlines()[0], fix))
    for name, value in model.state_dict().items():
        if not bool(torch.isfinite(value).all()):
            raise PolicyError("policy file %s: weights %s are not finite; %s" % (path, name, fix))
    model.eval()
    meta = dict(meta)
    meta["path"] = path
    return Policy(model, meta)


def policy_summary(policy):
    """Parameters and metadata, for logs."""
    n = sum(int(np.prod(p.shape)) for p in policy.model.parameters())
    return "%d parameters, obs %d, hidden %s" % (n, policy.obs_size, policy.meta.get("network", {}).get("hidden"))
