"""Small helpers the test modules share."""
import torch


def flat_params(m: torch.nn.Module) -> torch.Tensor:
    """A module's parameters as one flat tensor."""
    return torch.cat([p.detach().flatten() for p in m.parameters()])
