"""Experiments of the paper, each a protocol that writes a results folder."""
