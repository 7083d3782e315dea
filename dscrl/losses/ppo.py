"""One PPO phase of the goal-conditioned controller (paper section 4-B) on torchrl's parts."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE


def ppo_update(batch: TensorDictBase, loss: ClipPPOLoss, gae: GAE, optimizer, epochs: int, minibatch: int,
               max_grad_norm: float = 1.0) -> dict:
    """GAE on ``batch``, then ``epochs`` passes of clipped-surrogate steps over shuffled minibatches
    of ``minibatch`` transitions, the gradient's norm clipped to ``max_grad_norm``. Returns the mean
    of every scalar ``ClipPPOLoss`` output (objective, critic, entropy, KL, clip fraction, ...) and
    of the gradient norm before clipping, as floats.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
        >>> net = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(3, 4), NormalParamExtractor()),
        ...                        ["observation"], ["loc", "scale"])
        >>> actor = ProbabilisticActor(net, ["loc", "scale"], distribution_class=TanhNormal, return_log_prob=True)
        >>> critic = ValueOperator(torch.nn.Linear(3, 1), ["observation"])
        >>> loss = ClipPPOLoss(actor, critic)
        >>> gae = GAE(gamma=0.99, lmbda=0.95, value_network=critic)
        >>> batch = TensorDict({"observation": torch.randn(8, 3), "action": torch.rand(8, 2) * 1.8 - 0.9,
        ...     "action_log_prob": torch.zeros(8), "next": {"observation": torch.randn(8, 3),
        ...     "reward": torch.randn(8, 1), "done": torch.zeros(8, 1, dtype=torch.bool),
        ...     "terminated": torch.zeros(8, 1, dtype=torch.bool)}}, [8])
        >>> stats = ppo_update(batch, loss, gae, torch.optim.Adam(loss.parameters()), epochs=2, minibatch=4)
        >>> sorted(k for k in stats if k.startswith("loss_"))
        ['loss_critic', 'loss_entropy', 'loss_objective']
    """
    with torch.no_grad():
        gae(batch)
    flat = batch.reshape(-1)
    outputs = []
    for _ in range(epochs):
        for index in torch.randperm(flat.numel()).split(minibatch):
            out = loss(flat[index])
            total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
            optimizer.zero_grad()
            total.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(loss.parameters(), max_grad_norm)
            optimizer.step()
            out = out.detach()
            out.set("grad_norm", grad_norm.detach())
            outputs.append(out.apply(lambda x: x.float().mean()))
    stacked = torch.stack(outputs)
    return {key: float(stacked[key].mean()) for key in stacked.keys()}
