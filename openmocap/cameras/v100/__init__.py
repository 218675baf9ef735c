"""OptiTrack FLEX:V100 over pyusb: transport, protocol, device state and the camera.

The V100's own protocol is not public; this driver speaks its relatives'
(see ``protocol.py``), with every unconfirmed value configurable
(:class:`~openmocap.cameras.v100.device.V100Config`) and marked UNVERIFIED.
"""

from openmocap.cameras.v100.camera import StripeFrame, V100Camera, detect_stripes, open_v100_cameras
from openmocap.cameras.v100.device import StreamStalled, V100Config, V100Device
from openmocap.cameras.v100.transport import DeviceGone, TransportTimeout, UsbTransport

__all__ = [
    "DeviceGone", "StreamStalled", "StripeFrame", "TransportTimeout", "UsbTransport",
    "V100Camera", "V100Config", "V100Device", "detect_stripes", "open_v100_cameras",
]
