"""Motors service: eight cable-drive steppers behind one Zenoh command interface."""
