"""Shared contract: topics, QoS, message conversions, rigid transforms, camera conventions, session schema."""

__version__ = "0.1.0"
