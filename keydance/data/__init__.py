"""Prepared feature caches and their clip splits, transition windows, augmentation."""

from keydance.data.cache import Clip, find_clips, load_clips, prepare, read_index

__all__ = ["Clip", "find_clips", "load_clips", "prepare", "read_index"]
