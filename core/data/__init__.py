"""Inputs: BOP datasets, multi-view groups and linked instances, crops, surface samples."""
