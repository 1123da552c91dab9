"""Solve layer: localisation (the Rust LM behind ``localize``) and the
lookup-table compensation. Imports physics and the bottom layer."""
