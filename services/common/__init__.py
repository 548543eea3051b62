"""Shared foundation of every service: clock, messages, key expressions, bus and configuration."""
