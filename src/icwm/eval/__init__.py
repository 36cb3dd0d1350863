"""icwm.eval"""
