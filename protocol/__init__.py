"""Wire protocols and the client interface of Kardan.

Pure Python: imports neither ``plant`` nor ``app`` nor Qt.  The vocabulary shared by
every protocol lives in :mod:`protocol.types`; the one client interface the app talks to
is :class:`protocol.client.GimbalClient`.
"""
