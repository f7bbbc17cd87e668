"""GUI-free application logic.  Never imports Qt (ruff TID251 enforces it)."""
