"""Turn a command-line source (run directory or CSV log) into `report.RunInput`s."""

from __future__ import annotations

from pathlib import Path

from tvsjax._errors import UserError
from tvsjax.criteria.channels import load_csv, load_run_dir
from tvsjax.criteria.evaluate import KIND_CRITERIA
from tvsjax.criteria.report import RunInput


def inputs_from_path(
    path: Path, *, kind: str | None = None, t_event: float | None = None
) -> list[RunInput]:
    """A run directory gives one input per run whose kind has criteria (the event time from
    its manoeuvre builder); a CSV file needs `kind`. Raises `UserError` for anything else."""
    path = Path(path)
    if path.is_dir():
        from tvsjax import manoeuvres as man

        out = []
        for name, entry, log in load_run_dir(path):
            k = entry.get("kind")
            if k not in KIND_CRITERIA:
                continue
            te = t_event
            if te is None:
                try:
                    te = float(man.from_spec(k, **entry.get("args", {})).t_event)
                except UserError:
                    te = None
            out.append(RunInput(name=name, kind=k, log=log, t_event=te, source=str(path)))
        if not out:
            raise UserError(
                f"{path}: none of its runs is a test procedure with criteria "
                f"({sorted(KIND_CRITERIA)})"
            )
        return out
    if path.is_file():
        if kind is None:
            raise UserError(f"{path}: a CSV log needs --kind (one of {sorted(KIND_CRITERIA)})")
        return [
            RunInput(
                name=path.stem, kind=kind, log=load_csv(path), t_event=t_event, source=str(path)
            )
        ]
    raise UserError(f"{path}: no such run directory or log file")
