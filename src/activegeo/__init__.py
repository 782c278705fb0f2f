"""ActiveGeo: active cross-view object geo-localization (ActiveMoPT) and the SynthGeo benchmark."""

__version__ = "0.1.0"
