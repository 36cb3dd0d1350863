"""icwm.data"""
