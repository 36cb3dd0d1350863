"""icwm.models"""
