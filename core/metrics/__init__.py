"""Evaluation: pose errors (MSSD, MSPD, VSD), object symmetries, recall, BOP results files."""
