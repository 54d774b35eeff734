"""A mode's controller behind the safety envelope: what ``modes.make_controller`` returns."""
import torch

from .controller import Controller, Decision
from .safety import STATUS_REFUSED


class EnvelopedController(Controller):
    """A mode's controller behind the safety envelope (``safety.BatchedSafetyEnvelope``).

    Every setpoint the mode returns is filtered against the arm's measured joints; an arm whose
    command is refused holds its last setpoint and is done from then on, never localised (the
    robot node aborts there). ``refused`` (N,) says which arms were stopped. Other attributes
    are the mode's own.
    """

    def __init__(self, inner, envelope):
        self.inner = inner
        self.envelope = envelope
        self.mode = inner.mode
        n, dev = envelope.n, envelope.lower.device
        self.last_setpoint = torch.zeros(n, 6, dtype=envelope.lower.dtype, device=dev)
        self.refused = torch.zeros(n, dtype=torch.bool, device=dev)
        self.was_done = torch.zeros(n, dtype=torch.bool, device=dev)

    def __getattr__(self, name):  # the mode's estimate, scanner, step caps...
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    def reset(self, obs, mask=None):
        self.inner.reset(obs, mask)
        m = self.inner._mask(mask) if hasattr(self.inner, "_mask") else (
            torch.ones(self.envelope.n, dtype=torch.bool, device=self.refused.device) if mask is None
            else torch.as_tensor(mask, device=self.refused.device) != 0)
        self.envelope.set_box(obs.tip, obs.axis, m)
        self.last_setpoint = torch.where(m.unsqueeze(-1), obs.q.to(self.last_setpoint.dtype), self.last_setpoint)
        self.refused &= ~m
        self.was_done &= ~m

    def act(self, obs):
        decision = self.inner.act(obs)
        q, status = self.envelope.filter(obs.q, decision.q_setpoint, self.last_setpoint)
        self.refused = self.refused | (status == STATUS_REFUSED)
        # Refused, or done at an earlier cycle: hold the last setpoint sent (no creeping on after
        # a clipped final move).
        q = torch.where((self.refused | self.was_done).unsqueeze(-1), self.last_setpoint, q)
        self.last_setpoint = q
        done = torch.as_tensor(decision.done, device=q.device) | self.refused
        self.was_done = self.was_done | done
        localized = torch.as_tensor(decision.localized, device=q.device) & ~self.refused
        return Decision(q, done, localized, decision.phase)
