"""Test suite: unit, property and integration tests (services as real processes over Zenoh)."""
