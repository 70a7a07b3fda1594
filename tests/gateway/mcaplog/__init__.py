"""Tests of gateway.mcaplog."""
