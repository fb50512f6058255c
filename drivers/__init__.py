"""pdlor.drivers"""
