"""What a ``proposal=`` argument asks for: the one parser behind ``solve``, ``simulate``, ``Controller``,
``failure_curve``, ``calibrate_eta`` and the command line.

=========================================  ===========================================================
``proposal=``                              means
=========================================  ===========================================================
``"auto"`` (the default), ``AutoImportance``  automatic importance sampling (:mod:`saddlepath._planning.auto`)
``None``, ``"plain"``                      the paper's plain estimator (uncontrolled paths)
``"warm"``, a ``WarmStart``                proposals learnt from decision to decision (closed loops only)
a ``Proposal``, an array, a callable       that proposal (an array: open loop; a callable: state feedback)
an object with ``init`` and ``decide``     a closed loop's own :class:`~saddlepath.Sampler`
=========================================  ===========================================================

``True`` and ``False`` are the old spellings of ``"warm"`` and ``"plain"`` (they warn once).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .._deprecations import warn_once
from ..importance import Proposal, WarmStart, as_proposal
from ..importance.warm_start import DEFAULT_DEFENSIVE
from .auto import AutoImportance

__all__ = ["ProposalChoice", "parse_proposal"]

KINDS = ("plain", "auto", "warm", "fixed", "sampler")


@dataclass(frozen=True)
class ProposalChoice:
    """A parsed ``proposal=``: ``kind`` (one of :data:`KINDS`) and the settings object (``None`` for plain;
    an :class:`AutoImportance`, a ``WarmStart``, a ``Proposal`` or a sampler)."""

    kind: str
    value: Any = None


def parse_proposal(proposal, where: str = "solve") -> ProposalChoice:
    """The :class:`ProposalChoice` of a ``proposal=`` argument (module notes); a ``TypeError`` names what is
    accepted."""
    if proposal is True or proposal is False:
        warn_once(where, f"proposal={proposal}", "proposal='warm'" if proposal else "proposal='plain'", stacklevel=3)
        proposal = "warm" if proposal else None
    if proposal is None:
        return ProposalChoice("plain")
    if isinstance(proposal, str):
        if proposal == "plain":
            return ProposalChoice("plain")
        if proposal == "auto":
            return ProposalChoice("auto", AutoImportance())
        if proposal == "warm":
            return ProposalChoice("warm", WarmStart(defensive=DEFAULT_DEFENSIVE))
        raise TypeError(f"{where}: proposal must be 'auto', 'plain', 'warm', None, an AutoImportance, a WarmStart, a "
                        f"saddlepath.importance.Proposal, an array or a callable; got {proposal!r}")
    if isinstance(proposal, AutoImportance):
        return ProposalChoice("auto", proposal)
    if isinstance(proposal, WarmStart):
        return ProposalChoice("warm", proposal)
    if isinstance(proposal, Proposal):
        return ProposalChoice("fixed", proposal)
    if hasattr(proposal, "decide") and hasattr(proposal, "init"):
        return ProposalChoice("sampler", proposal)
    try:
        return ProposalChoice("fixed", as_proposal(proposal))
    except (TypeError, ValueError) as e:
        raise TypeError(f"{where}: proposal must be 'auto', 'plain', 'warm', None, an AutoImportance, a WarmStart, a "
                        f"saddlepath.importance.Proposal, an array or a callable; got {proposal!r} ({e})") from None
