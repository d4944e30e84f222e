"""The screen ``fourdmesh tui`` opens with: which G-code file, on which port."""

from __future__ import annotations

from pathlib import Path

from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.screen import Screen
from textual.widgets import Button, Footer, Input, Label, OptionList, Static
from textual.widgets.option_list import Option


def gcode_files(folder: Path, limit: int = 50) -> list[Path]:
    """G-code files in ``folder`` and one level below (design outputs), newest first."""
    found = [p for pattern in ("*.gcode", "*/*.gcode") for p in folder.glob(pattern) if p.is_file()]
    found.sort(key=lambda p: p.stat().st_mtime, reverse=True)
    return found[:limit]


def file_problem(text: str) -> str:
    """Why ``text`` cannot be the job file ("" when it can be); the job checks it fully."""
    if not text.strip():
        return "give a G-code file"
    path = Path(text.strip()).expanduser()
    if not path.exists():
        return f"{path}: no such file"
    if not path.is_file():
        return f"{path}: not a file"
    return ""


class SetupScreen(Screen[tuple[str, str] | None]):
    """Dismisses with ``(file, port)``, or None when the user quits."""

    BINDINGS = [
        Binding("escape", "quit_setup", "Quit"),
        Binding("ctrl+s", "start", "Start printing"),
    ]

    def __init__(self, file: str | None, port: str | None, ports: list[tuple[str, str]], *, error: str = ""):
        super().__init__()
        self.file, self.port, self.ports, self.error = file or "", port or "", ports, error
        self._file_problem_shown = False

    def compose(self) -> ComposeResult:
        with Vertical(id="setup"):
            yield Static("Print a G-code file", id="setup-title")
            yield Label("G-code file")
            yield Input(self.file, placeholder="path/to/pattern.gcode", id="file")
            yield OptionList(*[Option(str(p), id=f"file:{p}") for p in gcode_files(Path.cwd())],
                             id="files")
            yield Label("Port (a device, socket://host:port, or fake for the simulated printer)")
            yield Input(self.port, placeholder="/dev/ttyUSB0", id="port")
            yield OptionList(*[Option(f"{dev}  {desc}", id=f"port:{dev}") for dev, desc in self.ports],
                             id="ports")
            yield Static(self.error, id="setup-error")
            with Horizontal(classes="buttons"):
                yield Button("Start printing (ctrl+s)", id="start", variant="primary")
                yield Button("Quit (Esc)", id="quit")
        yield Footer()

    def on_mount(self) -> None:
        self.query_one("#file" if not self.file else "#port", Input).focus()

    def on_option_list_option_selected(self, event: OptionList.OptionSelected) -> None:
        kind, _, value = (event.option.id or "").partition(":")
        self.query_one(f"#{kind}", Input).value = value

    def on_input_changed(self, event: Input.Changed) -> None:
        # Only a file problem found here is cleared here: the error of a failed start stays.
        if event.input.id != "file":
            return
        problem = file_problem(event.value) if event.value else ""
        if problem or self._file_problem_shown:
            self.query_one("#setup-error", Static).update(problem)
        self._file_problem_shown = bool(problem)

    def on_input_submitted(self, event: Input.Submitted) -> None:
        if event.input.id == "file":
            self.query_one("#port", Input).focus()
        else:
            self.action_start()

    def on_button_pressed(self, event: Button.Pressed) -> None:
        if event.button.id == "start":
            self.action_start()
        else:
            self.action_quit_setup()

    def action_start(self) -> None:
        file = self.query_one("#file", Input).value.strip()
        port = self.query_one("#port", Input).value.strip()
        problem = file_problem(file) or ("" if port else "give a port (or fake for the simulated printer)")
        if problem:
            self.query_one("#setup-error", Static).update(problem)
            self._file_problem_shown = True
            return
        self.dismiss((file, port))

    def action_quit_setup(self) -> None:
        self.dismiss(None)
