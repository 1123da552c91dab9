"""Tests of magrs.evaluate (Table I, the demo's pieces) and the ML commands."""
