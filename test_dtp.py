"""Tests for dtp: each checks the code against a reference outside it (PyBullet's renderer, the DDPM
closed forms, CALVIN's metric definition, hand-made cases).   Run: python -m pytest -q test_dtp.py
"""
import numpy as np
import pytest
import torch


# ==== sim ====


# ==== dtm ====


# ==== policy ====


# ==== evaluate ====
