"""Plate solvers behind one small interface (see ``starfusion.solvers.base``)."""
