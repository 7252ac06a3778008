"""Helpers shared by the model commands: parse, check and warn, the same way everywhere."""

from __future__ import annotations

import sys
from collections.abc import Sequence as Seq

from common.assembly import check_assembly
from common.catalogue import Catalogue, default_catalogue, load_catalogue
from common.sequence import Sequence, parse_sequence

__all__ = ["load_sequence"]


def load_sequence(text: str, extra_catalogues: Seq[str] = ()) -> tuple[Sequence, Catalogue]:
    """Parse and check a sequence; print grid warnings on stderr. Raises MoirsError."""
    catalogue = load_catalogue(extra_catalogues) if extra_catalogues else default_catalogue()
    sequence = parse_sequence(text, catalogue)
    for warning in check_assembly(sequence, catalogue):
        print(f"warning: {warning}", file=sys.stderr)
    return sequence, catalogue
