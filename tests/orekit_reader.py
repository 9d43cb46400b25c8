"""An independent, strict reader of the CCSDS messages: Orekit (Java, through ``orekit-jpype``).

Orekit's CCSDS parsers check the standard's mandatory keys (OBJECT_ID, ...), the number of values of
each data line for its type, the time systems, frames and units; they share nothing with the
``ccsds-ndm-py`` writer. Offline set-up, with nothing downloaded:

* leap seconds: ``tests/data/orekit/tai-utc.dat``, the USNO/BIH table ``TAI - UTC = A + (MJD - B) C``
  (1961 to 2017), the only Orekit data file the parsers need (CREATION_DATE is UTC); the table is
  checked against ERFA's ``eraDat`` in tests/test_ccsds_orekit.py;
* the Earth (CENTER_NAME = EARTH) and the ICRF (REF_FRAME_A): Orekit builds both from JPL ephemeris
  files; here a Python body (JPype interface) stands in, with Orekit's own GCRF as its frame and the
  EGM96/WGS-84 GM. The ICRF stand-in has the GCRF's axes, which is all an attitude needs.

``orekit()`` starts the JVM once per process and returns the Orekit classes used by the tests.
"""
from __future__ import annotations

from pathlib import Path

DATA = Path(__file__).parent / "data" / "orekit"
GM_EARTH_M3_S2 = 3.986004418e14
_CACHE = {}


def orekit():
    """A namespace of Orekit classes, the JVM started and the data set up (None without Java/Orekit)."""
    if "ns" in _CACHE:
        return _CACHE["ns"]
    import shutil

    if shutil.which("java") is None:
        _CACHE["ns"] = None
        return None
    import orekit_jpype

    orekit_jpype.initVM()
    from java.io import File
    from jpype import JImplements, JOverride
    from org.orekit.bodies import CelestialBodyFactory
    from org.orekit.data import DataContext, DataSource, DirectoryCrawler

    ctx = DataContext.getDefault()
    ctx.getDataProvidersManager().addProvider(DirectoryCrawler(File(str(DATA))))

    @JImplements("org.orekit.bodies.CelestialBody")
    class _Earth:
        @JOverride
        def getInertiallyOrientedFrame(self):
            return ctx.getFrames().getGCRF()

        @JOverride
        def getBodyOrientedFrame(self):
            return ctx.getFrames().getGCRF()

        @JOverride
        def getGM(self):
            return GM_EARTH_M3_S2

        @JOverride
        def getName(self):
            return "Earth"

        @JOverride
        def getPosition(self, date, frame):
            raise RuntimeError("no ephemeris in the test set-up")

    @JImplements("org.orekit.bodies.CelestialBodyLoader")
    class _Loader:
        @JOverride
        def loadCelestialBody(self, name):
            return _Earth()

    bodies = ctx.getCelestialBodies()
    bodies.addCelestialBodyLoader(CelestialBodyFactory.EARTH, _Loader())
    bodies.addCelestialBodyLoader(CelestialBodyFactory.SOLAR_SYSTEM_BARYCENTER, _Loader())

    from org.orekit.files.ccsds.ndm import ParserBuilder
    from org.orekit.time import AbsoluteDate, TimeScalesFactory

    class NS:
        pass

    ns = NS()
    ns.DataSource, ns.File, ns.ParserBuilder = DataSource, File, ParserBuilder
    ns.AbsoluteDate, ns.TimeScalesFactory, ns.ctx = AbsoluteDate, TimeScalesFactory, ctx
    _CACHE["ns"] = ns
    return ns


def parse(kind: str, path):
    """Parse ``path`` with Orekit's strict parser of ``kind`` ("Aem", "Oem", "Opm"); raises on a defect."""
    ns = orekit()
    parser = getattr(ns.ParserBuilder(), f"build{kind}Parser")()
    return parser.parseMessage(ns.DataSource(ns.File(str(path))))


def tai_seconds(date, ref_iso="1968-09-25T00:00:00.000"):
    """SI seconds of an Orekit date after ``ref_iso`` read in TAI."""
    ns = orekit()
    return float(date.durationFrom(ns.AbsoluteDate(ref_iso, ns.TimeScalesFactory.getTAI())))
