"""Tests of magrs.learn (PIRNet, its training, the direct variant)."""
