"""Tests of gateway.uplink."""
