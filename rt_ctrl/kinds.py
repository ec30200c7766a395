"""Controller kind names (no numba here, so the command line starts fast)."""

from __future__ import annotations

KINDS = {"tppc": 0, "nfppc": 1, "nfppc-ed": 2, "pd": 3, "ctc": 4}
RECOMMENDED = "nfppc-ed"
KIND_HELP = {
    "tppc": "traditional PPC [32]: the same transform with psi = 1",
    "nfppc": "the paper's NF-PPC exactly as printed: clock-driven shift (7), P = psi (26)",
    "nfppc-ed": "project variant: error-driven shift with a bounded loop gain (docs/controllers.md)",
    "pd": "baseline: PD on s, u = -K s (K = controller.pd_gain; model-free)",
    "ctc": "baseline, MODEL-BASED: computed torque with the nominal arm (plant.m, l, J, g, friction), "
           "s' = -K_c s nominally",
    "recommended": f"alias of {RECOMMENDED}",
}


def canonical_kind(kind: str) -> str:
    """Resolve "recommended" and validate a controller kind name."""
    k = RECOMMENDED if kind == "recommended" else kind
    if k not in KINDS:
        raise ValueError(f"unknown controller kind {kind!r} (choose from {', '.join(KIND_HELP)})")
    return k
