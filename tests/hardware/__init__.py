"""Tests of magrs.hardware (a package so its modules share ``_support``)."""
