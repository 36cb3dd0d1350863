"""icwm.train"""
