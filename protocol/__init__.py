"""zenav's contract between processes: messages and their codec, key expressions, the
exported-policy format, observation / action spaces and the camera geometry they share.
The message spec is ``MESSAGES.md``.

Imports no Zenoh, MCAP or plotting code and no other zenav package.
"""
