"""The cell runtime: wires PLC events -> state machine -> activities (solver, robot, motion
capture) -> journal (the recorder), and mirrors the machine to the PLC's status block.

`core` (CellRuntime: start/close, feed/apply, the mirror) builds and owns the other three:
`activities` (what each effect runs: drivers in, a states.Input out), `journal` (the runs,
their ids and every recorder call) and `supervisor` (task deaths, the systemd watchdog, the
robot link). They import each other only in that direction: core -> activities -> journal;
supervisor and journal import no other part of the runtime. See docs/dev/architecture.md.
"""

from cellctl.runtime.core import CellRuntime, RecipeReloadResult
from cellctl.runtime.journal import stamp

__all__ = ["CellRuntime", "RecipeReloadResult", "stamp"]
