"""Time synchronisation of mapped streams onto one uniform fps grid."""

from prowam_data.sync.resample import NS_PER_S, Resampled, Stream, SyncError, SyncReport, make_grid, resample

__all__ = ["NS_PER_S", "Resampled", "Stream", "SyncError", "SyncReport", "make_grid", "resample"]
