"""Verification: match candidates checked by registering the two scans read back from their logs.

Above retrieval in the data flow: it takes a matches table, reads the scans the index names
(:mod:`cvtstream.sources.readback`), registers each candidate pair with small_gicp
(:mod:`.registration`) from the estimated yaw, and fills the matches v2 columns: status,
fitness, inlier ratio, the relative pose and its error against the ground truth.
"""

from cvtstream.verification.registration import (
    Registration,
    VerifySettings,
    accepted,
    prepare,
    register,
    yaw_transform,
)

__all__ = ["Registration", "VerifySettings", "accepted", "prepare", "register", "yaw_transform"]
