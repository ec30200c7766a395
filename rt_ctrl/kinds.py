"""Controller kinds: the `Law` of each kind name (no numba here, so the command line starts fast)."""

from __future__ import annotations

from enum import IntEnum


class Law(IntEnum):
    """The control law a Controller runs; `law.step_kernel` compares with these members (numba constants)."""

    TPPC = 0  # traditional PPC [32]: ψ = 1
    NFPPC = 1  # the paper's NF-PPC as printed: clock-driven shift (7), P = ψ (26)
    NFPPC_ED = 2  # the project's error-driven NF-PPC (the recommended law)
    PD = 3  # baseline: u = −K s
    CTC = 4  # baseline: computed torque with the nominal model


KINDS: dict[str, Law] = {"tppc": Law.TPPC, "nfppc": Law.NFPPC, "nfppc-ed": Law.NFPPC_ED, "pd": Law.PD,
                         "ctc": Law.CTC}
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
