"""The benchmark rows of the paper's tables as plugin settings, shared by every tier."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Row:
    """A benchmark row: policy fields at training, and fields overridden at evaluation on that checkpoint."""

    id: str
    label: str
    train: dict[str, Any]
    infer: dict[str, Any] = field(default_factory=dict)

    @property
    def train_id(self) -> str:
        """Rows with equal training fields share one trained checkpoint."""
        return ",".join(f"{k}={v}" for k, v in sorted(self.train.items()))


ROWS: tuple[Row, ...] = (
    Row("cf", "cf (full, NFE 2)", {"method": "cf"}),
    Row("flow10", "flow NFE 10", {"method": "flow"}, {"num_inference_steps": 10}),
    Row("flow2", "flow NFE 2 (same ckpt)", {"method": "flow"}, {"num_inference_steps": 2}),
    Row("mip", "mip (NFE 2)", {"method": "mip"}),
    Row("cf_no_phase1", "cf w/o Phase I", {"method": "cf", "phase1_steps": 0}),
    Row("cf_no_phase2", "cf w/o Phase II", {"method": "cf", "force_phase": 1}),
    Row("cf_no_variance", "cf w/o variance modelling", {"method": "cf", "variance_modeling": False}),
    Row("cf_nfe1", "cf w/o refinement (NFE 1)", {"method": "cf"}, {"refinement": False}),
    Row("cf_release", "cf release recipe", {"method": "cf", "recipe": "release"}),
)

# A training field value that a tier replaces with the path of its flow row's checkpoint (same task and seed).
FLOW_TEACHER = "@flow"


def shortcut_rows(prefix: str, label: str, train: dict[str, Any]) -> tuple[Row, ...]:
    """One shortcut checkpoint evaluated at NFE 1, 2 and 4 (``num_inference_steps`` set at evaluation)."""
    return tuple(
        Row(f"{prefix}{k}", f"{label}, NFE {k}", train, {"num_inference_steps": k}) for k in (1, 2, 4)
    )


# The plugin's default shortcut (distilled from its own smallest-step prediction): in every tier.
SHORTCUT_ROWS = shortcut_rows("shortcut", "shortcut (distil, own d_min)", {"method": "shortcut"})
# The other two target sources of the shortcut issue, measured in the synthetic tier.
SHORTCUT_VARIANT_ROWS = (
    *shortcut_rows(
        "shortcut_sc",
        "shortcut (self-consistency)",
        {"method": "shortcut", "shortcut_targets": "consistency"},
    ),
    *shortcut_rows(
        "shortcut_teacher",
        "shortcut (distil, flow teacher)",
        {"method": "shortcut", "shortcut_teacher_path": FLOW_TEACHER},
    ),
)
ROWS = (*ROWS, *SHORTCUT_ROWS)
ROWS_BY_ID = {row.id: row for row in (*ROWS, *SHORTCUT_VARIANT_ROWS)}

__all__ = ["FLOW_TEACHER", "ROWS", "ROWS_BY_ID", "SHORTCUT_ROWS", "SHORTCUT_VARIANT_ROWS", "Row"]
