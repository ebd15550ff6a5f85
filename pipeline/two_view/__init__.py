"""two_view"""
