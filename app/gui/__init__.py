"""The PySide6 operator GUI: `refscan gui` (app/gui/launch.py), built in app/gui/main_window.py."""
