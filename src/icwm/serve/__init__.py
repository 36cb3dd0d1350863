"""icwm.serve"""
