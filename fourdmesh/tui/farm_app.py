"""The farm screen: one row per printer of `fourdmesh print OUTDIR --tui` (a design in pieces).

Rows show each printer's state, bed, progress and temperatures; keys act on the selected row:
``p`` pause, ``r`` resume, ``c`` cancel its job, Enter or ``b`` "the bed is cleared" when that
printer waits for it, ``s`` stop it before its next bed, ``q`` quit (asks again while printers run, then
cancels them). The farm (fourdmesh.printer.farm.Farm) runs in a thread; the screen only reads
its rows and calls its methods.
"""

from __future__ import annotations

import threading

from textual import work
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.widgets import DataTable, Footer, Header, Static

COLUMNS = ("printer", "state", "bed", "progress", "hotend", "bed °C", "done", "message")


class ClearQuestions:
    """Farm.ask_clear for the screen: a printer's worker waits until its row is answered."""

    def __init__(self):
        self.waiting: dict[int, tuple[threading.Event, list]] = {}
        self.lock = threading.Lock()

    def __call__(self, port, bed) -> bool:  # not used: the farm asks per row
        raise RuntimeError("ClearQuestions answers per row")

    def for_row(self, i: int, bed) -> bool:
        event, answer = threading.Event(), []
        with self.lock:
            self.waiting[i] = (event, answer)
        event.wait()
        return bool(answer and answer[0])

    def answer(self, i: int, yes: bool) -> bool:
        with self.lock:
            pending = self.waiting.pop(i, None)
        if pending is None:
            return False
        pending[1].append(yes)
        pending[0].set()
        return True

    def answer_all(self, yes: bool) -> None:
        for i in list(self.waiting):
            self.answer(i, yes)


class FarmApp(App):
    TITLE = "fourdmesh farm"
    BINDINGS = [Binding("p", "pause", "pause"), Binding("r", "resume", "resume"), Binding("c", "cancel", "cancel job"),
                Binding("b", "cleared", "bed cleared"), Binding("s", "stop_printer", "stop printer"),
                Binding("q", "quit_farm", "quit")]

    def __init__(self, farm, questions: ClearQuestions):
        super().__init__()
        self.farm, self.questions = farm, questions
        self.rows_out = None  # the farm's rows once it has finished
        self._quit_armed = False

    def compose(self) -> ComposeResult:
        yield Header()
        yield DataTable(id="printers", cursor_type="row", zebra_stripes=True)
        yield Static("", id="note")
        yield Footer()

    def on_mount(self) -> None:
        table = self.query_one(DataTable)
        table.add_columns(*COLUMNS)
        for i, row in enumerate(self.farm.rows):
            table.add_row(*self._cells(i), key=str(i))
        self.run_farm()
        self.set_interval(0.2, self.refresh_rows)

    @work(thread=True, exclusive=True)
    def run_farm(self) -> None:
        self.rows_out = self.farm.run()
        self.call_from_thread(self.refresh_rows)

    def _cells(self, i: int) -> tuple:
        r = self.farm.rows[i]
        waiting = i in self.questions.waiting
        total = f"/{r.lines_total}" if r.lines_total else ""
        return (r.port, "CLEAR BED (Enter)" if waiting else r.state, r.bed or "-",
                f"{r.lines_acked}{total} {100 * r.fraction:5.1f}%",
                "-" if r.hotend_c is None else f"{r.hotend_c:.0f}", "-" if r.bed_c is None else f"{r.bed_c:.0f}",
                ", ".join(r.done) or "-", (r.failed and f"FAILED {r.failed}: ") + r.message[:60])

    def refresh_rows(self) -> None:
        table = self.query_one(DataTable)
        for i in range(len(self.farm.rows)):
            for c, value in enumerate(self._cells(i)):
                table.update_cell(str(i), table.ordered_columns[c].key, value)
        left = self.farm.remaining
        self.query_one("#note", Static).update(
            ("finished: " if self.rows_out is not None else "") + (f"beds waiting: {', '.join(left)}" if left else
                                                                  "no bed waiting"))

    def selected(self) -> int:
        return self.query_one(DataTable).cursor_row

    def action_pause(self) -> None:
        self.farm.pause(self.selected())

    def action_resume(self) -> None:
        self.farm.resume(self.selected())

    def action_cancel(self) -> None:
        self.farm.cancel(self.selected())

    def action_cleared(self) -> None:
        self.questions.answer(self.selected(), True)

    def on_data_table_row_selected(self, event: DataTable.RowSelected) -> None:
        self.questions.answer(event.cursor_row, True)  # Enter on a row (DataTable's own key)

    def action_stop_printer(self) -> None:
        self.questions.answer(self.selected(), False)

    def action_quit_farm(self) -> None:
        if self.rows_out is not None or not self.farm.running:
            self.exit(self.rows_out)
            return
        if not self._quit_armed:
            self._quit_armed = True
            self.query_one("#note", Static).update("printers are running: q again cancels every job and quits")
            return
        self.farm.stop()
        self.questions.answer_all(False)
        self.exit(None)


def run_farm_tui(farm) -> list | None:
    """Run the screen over a farm whose ask_clear is a ClearQuestions; returns the farm's rows."""
    questions = farm.ask_clear if isinstance(farm.ask_clear, ClearQuestions) else ClearQuestions()
    farm.ask_clear = questions
    app = FarmApp(farm, questions)
    app.run()
    return farm.rows
