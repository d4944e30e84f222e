"""Modal questions: a yes/no confirmation and the choice of what to do with a running job on quit."""

from __future__ import annotations

from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.screen import ModalScreen
from textual.widgets import Button, Static


class ConfirmScreen(ModalScreen[bool]):
    """Ask before something that cannot be undone; dismisses with True (y) or False (n / Esc)."""

    CSS_PATH = "dialogs.tcss"
    BINDINGS = [
        Binding("y", "answer(True)", "Yes"),
        Binding("n", "answer(False)", "No"),
        Binding("escape", "answer(False)", "No", show=False),
    ]

    def __init__(self, question: str, *, yes: str = "Yes", no: str = "No", danger: bool = False):
        super().__init__(classes="dialog-screen")
        self.question, self.yes, self.no, self.danger = question, yes, no, danger

    def compose(self) -> ComposeResult:
        with Vertical(classes="dialog"):
            yield Static(self.question, classes="question")
            with Horizontal(classes="buttons"):
                yield Button(f"{self.yes} (y)", id="yes", variant="error" if self.danger else "primary")
                yield Button(f"{self.no} (n)", id="no", variant="default")

    def on_mount(self) -> None:
        # The harmless answer has the focus, so a stray Enter never confirms.
        self.query_one("#no", Button).focus()

    def action_answer(self, value: bool) -> None:
        self.dismiss(value)

    def on_button_pressed(self, event: Button.Pressed) -> None:
        event.stop()
        self.dismiss(event.button.id == "yes")


class LeaveScreen(ModalScreen[str]):
    """What to do with the printer before leaving: ``pause``, ``cancel`` or ``stay``.

    ``paused`` says the job is already paused, so the first choice only leaves it so.
    """

    CSS_PATH = "dialogs.tcss"
    BINDINGS = [
        Binding("p", "choose('pause')", "Pause and quit"),
        Binding("c", "choose('cancel')", "Cancel job and quit"),
        Binding("escape", "choose('stay')", "Stay"),
        Binding("s", "choose('stay')", "Stay", show=False),
    ]

    def __init__(self, *, paused: bool, journal: str | None):
        super().__init__(classes="dialog-screen")
        self.paused, self.journal = paused, journal

    def compose(self) -> ComposeResult:
        where = f" The journal {self.journal} resumes it later." if self.journal else ""
        if self.paused:
            question = ("The job is paused. Leave it paused (the head stays parked and the hotend "
                        f"warm) or cancel it?{where}")
            first = "Leave it paused (p)"
        else:
            question = ("A job is running. Quitting never leaves the printer running blind: pause it "
                        f"(park, keep temperatures) or cancel it (heaters off).{where}")
            first = "Pause, then quit (p)"
        with Vertical(classes="dialog"):
            yield Static(question, classes="question")
            with Horizontal(classes="buttons"):
                yield Button(first, id="pause", variant="primary")
                yield Button("Cancel the job (c)", id="cancel", variant="error")
                yield Button("Stay (Esc)", id="stay", variant="default")

    def on_mount(self) -> None:
        self.query_one("#stay", Button).focus()

    def action_choose(self, choice: str) -> None:
        self.dismiss(choice)

    def on_button_pressed(self, event: Button.Pressed) -> None:
        event.stop()
        self.dismiss(event.button.id)
