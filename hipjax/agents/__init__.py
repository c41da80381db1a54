"""Agents: one module per algorithm, each exposing pure init / act / update."""
