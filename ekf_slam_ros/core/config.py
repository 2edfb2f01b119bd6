# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""Config-dataclass fields that carry their unit, description and range for the ROS table."""

from __future__ import annotations

from dataclasses import field
from typing import Any


def param_field(default: Any, unit: str, description: str, *, low: float | None = None,
                high: float | None = None, low_open: bool = False, high_open: bool = False,
                choices: tuple = ()) -> Any:
    """
    Return a dataclass field whose metadata feeds the ROS parameter table.

    Parameters
    ----------
    default : Any
        The field's default value.
    unit : str
        Its unit ('' when none).
    description : str
        What it means, for the parameter descriptor and the README.
    low, high : float, optional
        Allowed range, inclusive unless ``low_open`` / ``high_open``.
    low_open, high_open : bool
        The bound itself is not allowed (a value must be > low, < high).
    choices : tuple
        Allowed values of a string field.

    Returns
    -------
    dataclasses.Field
        The field.

    """
    meta: dict[str, Any] = {'unit': unit, 'description': description}
    if low is not None:
        meta['min'] = low
    if high is not None:
        meta['max'] = high
    if low_open:
        meta['min_open'] = True
    if high_open:
        meta['max_open'] = True
    if choices:
        meta['choices'] = tuple(choices)
    return field(default=default, metadata=meta)
