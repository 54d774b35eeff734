"""The Phase II policy's network: a small actor-critic MLP and the ``Policy`` that wraps it.

``Policy.act`` gives the deterministic action (the Gaussian's mean) that the evaluation and the
robot use; ``sequential_forward`` runs the actor without the module-call machinery (the same
bits, faster at a batch of one). The file format is in ``policy_file``.
"""
import json
import math

import torch
from torch import nn
from torch.nn import functional as F

from ..config import Field
from .policy_observation import CODE_VERSION, observation_size

NETWORK_SCHEMA = {
    "hidden": Field(list, [64, 64], "hidden layer sizes of actor and critic (tanh)", low=1, high=4096),
    "log_std_init": Field(float, -0.5, "initial log standard deviation of the Gaussian policy", low=-10.0, high=2.0),
}


class PolicyError(ValueError):
    """A policy file or observation that cannot be used; the message names the file and the fix."""



def _mlp(sizes, out, out_gain):
    layers, prev = [], sizes[0]
    for h in sizes[1:]:
        lin = nn.Linear(prev, h)
        nn.init.orthogonal_(lin.weight, math.sqrt(2.0))
        nn.init.zeros_(lin.bias)
        layers += [lin, nn.Tanh()]
        prev = h
    last = nn.Linear(prev, out)
    nn.init.orthogonal_(last.weight, out_gain)
    nn.init.zeros_(last.bias)
    layers.append(last)
    return nn.Sequential(*layers)


class ActorCritic(nn.Module):
    """Gaussian policy over pre-squash actions u (state-independent log std) and a value head."""

    def __init__(self, obs_size, act_size=6, hidden=(64, 64), log_std_init=-0.5):
        super().__init__()
        hidden = [int(h) for h in hidden]
        self.obs_size, self.act_size = int(obs_size), int(act_size)
        self.actor = _mlp([self.obs_size] + hidden, self.act_size, 0.01)
        self.critic = _mlp([self.obs_size] + hidden, 1, 1.0)
        self.log_std = nn.Parameter(torch.full((self.act_size,), float(log_std_init)))

    def mean(self, x):
        return self.actor(x)

    def value(self, x):
        return self.critic(x).squeeze(-1)

    def distribution(self, x):
        mu = self.actor(x)
        return torch.distributions.Normal(mu, self.log_std.exp().expand_as(mu))


class Policy:
    """A loaded (or freshly made) policy: the network plus the metadata it was trained with."""

    def __init__(self, model, meta):
        self.model = model
        self.meta = dict(meta)
        self.obs_config = dict(meta["observation"])
        self.obs_size = int(meta["obs_size"])

    @torch.no_grad()
    def act(self, x):
        """Deterministic pre-squash action (the Gaussian's mean) for observations x (N, size)."""
        if x.dim() != 2 or x.shape[1] != self.obs_size:
            raise PolicyError("policy %s expects observations of size %d, got shape %s"
                              % (self.meta.get("path", "<memory>"), self.obs_size, tuple(x.shape)))
        return sequential_forward(self.model.actor, x)


def sequential_forward(seq, x):
    """``seq(x)`` for an ``nn.Sequential``, calling ``F.linear`` and ``torch.tanh`` for its Linear
    and Tanh layers: the very functions those modules' ``forward`` calls (the same result, to the
    bit), without the module-call machinery, which is most of the time of our small MLP at a
    batch of one. Other layers (and modules with hooks) are called as modules."""
    for layer in seq:
        kind = type(layer)
        if kind is nn.Linear and not layer._forward_hooks and not layer._forward_pre_hooks:
            x = F.linear(x, layer.weight, layer.bias)
        elif kind is nn.Tanh and not layer._forward_hooks and not layer._forward_pre_hooks:
            x = torch.tanh(x)
        else:
            x = layer(x)
    return x


def make_policy(obs_config, network_config=None, seed=0):
    """A new, untrained ``Policy`` for this observation config (seeded initialisation)."""
    network_config = dict(NETWORK_SCHEMA_DEFAULTS, **(network_config or {}))
    size = observation_size(obs_config["history_steps"])
    gen_state = torch.random.get_rng_state()
    torch.manual_seed(int(seed))
    model = ActorCritic(size, 6, network_config["hidden"], network_config["log_std_init"])
    torch.random.set_rng_state(gen_state)
    meta = {"obs_size": size, "act_size": 6, "observation": _jsonable(obs_config),
            "network": _jsonable(network_config), "code_version": CODE_VERSION}
    return Policy(model, meta)


NETWORK_SCHEMA_DEFAULTS = {k: f.default for k, f in NETWORK_SCHEMA.items()}


def _jsonable(d):
    return json.loads(json.dumps(d))
