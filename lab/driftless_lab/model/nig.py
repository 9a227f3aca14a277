"""The evidential Normal-Inverse-Gamma head: constraints, loss, predictive moments.

Raw head order r[0..8]: gamma_x, gamma_y, nu_x, nu_y, alpha_x, alpha_y, beta_x, beta_y.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

ORDER = ["gamma_x", "gamma_y", "nu_x", "nu_y", "alpha_x", "alpha_y", "beta_x", "beta_y"]


def nig_from_raw(r: torch.Tensor, scale: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Physical NIG parameters [..., 8] in ORDER from raw head outputs.

    gamma = offset + scale * r_gamma; nu = softplus; alpha = softplus + 1; beta = softplus * scale^2.
    With scale = 1, offset = 0 they are the parameters in normalized target units."""
    gamma = offset + scale * r[..., 0:2]
    nu = F.softplus(r[..., 2:4])
    alpha = F.softplus(r[..., 4:6]) + 1.0
    beta = F.softplus(r[..., 6:8]) * (scale * scale)
    return torch.cat([gamma, nu, alpha, beta], dim=-1)


def split(nig: torch.Tensor):
    return nig[..., 0:2], nig[..., 2:4], nig[..., 4:6], nig[..., 6:8]


def nig_nll(v, gamma, nu, alpha, beta):
    """Negative log of the NIG marginal (a Student-t), paper eq. L_NLL, elementwise."""
    omega = 2.0 * beta * (1.0 + nu)
    return (0.5 * torch.log(math.pi / nu) - alpha * torch.log(omega)
            + (alpha + 0.5) * torch.log(nu * (v - gamma) ** 2 + omega)
            + torch.lgamma(alpha) - torch.lgamma(alpha + 0.5))


def evidential_loss(v, nig, lam: float = 4.0):
    """Mean of NLL + lam * |v - gamma| (2 nu + alpha) over all elements (both axes)."""
    gamma, nu, alpha, beta = split(nig)
    nll = nig_nll(v, gamma, nu, alpha, beta)
    reg = (v - gamma).abs() * (2.0 * nu + alpha)
    return (nll + lam * reg).mean(), nll.mean(), reg.mean()


def predictive(nig):
    """(mean, aleatoric var, epistemic var, total var, student-t df, student-t scale)."""
    gamma, nu, alpha, beta = split(nig)
    alea = beta / (alpha - 1.0)
    epi = beta / (nu * (alpha - 1.0))
    df = 2.0 * alpha
    t_scale = torch.sqrt(beta * (1.0 + nu) / (nu * alpha))
    return gamma, alea, epi, alea + epi, df, t_scale
