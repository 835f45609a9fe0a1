"""PyTorch support (``pip install 'viewbank[torch]'``): datasets of view pairs
(:class:`ViewBankDataset`, :class:`ViewBankIterable`, :class:`ViewBankSampler`), differentiable
frame changes (:mod:`viewbank.torch.geometry`) and the OC-VLA++ losses
(:mod:`viewbank.torch.losses`)."""

from . import geometry, losses
from .data import ViewBankDataset, ViewBankIterable, ViewBankSampler

__all__ = ["ViewBankDataset", "ViewBankIterable", "ViewBankSampler", "geometry", "losses"]
