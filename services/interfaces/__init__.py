"""The shared interface package: message types that more than one service speaks, by domain."""
