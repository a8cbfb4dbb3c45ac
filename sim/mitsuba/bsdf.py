"""RIG.md's reflectance model (eq. 1) as a Mitsuba 3 BSDF, `refscan_rig`, with importance sampling.

Written from RIG.md alone (estimation/core/brdf.py is not imported: the point is an independent forward model).
In the local shading frame (z = normal), with wi towards the viewer (V) and wo towards the light (L):

    f cos(theta_d) = (rho_d / pi) cos(theta_d) + rho_s exp(-theta_r^2 / (2 sigma^2)) / cos(theta_v)

theta_d = angle(N, wo), theta_v = angle(N, wi), theta_r = angle(N, H), H = normalize(wi + wo); zero unless both
cosines are positive. Two-sided by default: a back-side hit is shaded with the normal flipped towards the viewer
(as refscan's tracer does for the built-in scenes). Properties: `rho_d` (RGB texture), `rho_s` (RGB texture),
`sigma` (float texture, radians), `two_sided` (boolean, default true; false: a back-side hit reflects nothing,
as refscan's model of a scanned surface, which is seen from its front only, e.g. `refscan export`'s scenes).
Sampling: a one-sample mixture, chosen with probability mean(rho_s)/(mean(rho_d)+mean(rho_s)), of the
cosine-weighted hemisphere and a half vector whose angle from N is Rayleigh(sigma) (density
exp(-theta^2/2sigma^2) theta/sigma^2 in theta, uniform azimuth), reflected about H; `pdf` is the mixture's density
of wo, so the estimator stays unbiased for any mixture weight.
"""

from __future__ import annotations

import math
from types import ModuleType

from sim.mitsuba.runtime import load_mitsuba

PLUGIN = "refscan_rig"
# Cosines at or below this count as unlit / unseen (RIG.md: lit and seen only where L.N > 0 and V.N > 0); it keeps
# the lobe's 1/cos(theta_v) finite in float32.
COS_EPS = 1e-6
# Below this half-vector angle the Rayleigh density's theta/sin(theta) is taken as its limit 1 (float32).
SMALL_ANGLE = 1e-4
# Flag bits of the two components: 0 the Lambert term, 1 the glossy lobe.
DIFFUSE, GLOSSY = 0, 1


def register(mi: ModuleType | None = None) -> None:
    """Register `refscan_rig` with Mitsuba for its current variant (loads Mitsuba when mi is None)."""
    mi = load_mitsuba() if mi is None else mi
    cls = rig_bsdf_class(mi)
    mi.register_bsdf(PLUGIN, lambda props: cls(props))


def rig_bsdf_class(mi: ModuleType) -> type:
    """The BSDF class for mitsuba's current variant (mi.BSDF differs per variant, so it is made per call)."""
    import drjit as dr  # lazy: Dr.Jit comes with the optional Mitsuba extra

    def flip_to(v, s):
        """v with its z (normal) component multiplied by the side sign s."""
        return mi.Vector3f(v.x, v.y, v.z * s)

    def half_angle(h):
        """angle(N, H) for a unit H in the local frame; atan2 keeps small angles exact in float32."""
        return dr.atan2(dr.sqrt(dr.square(h.x) + dr.square(h.y)), h.z)

    def channel_mean(c):
        return (c[0] + c[1] + c[2]) / 3.0

    class RigBSDF(mi.BSDF):
        """RIG.md eq. 1 as a BSDF (see the module docstring)."""

        def __init__(self, props) -> None:
            mi.BSDF.__init__(self, props)
            self.rho_d = props.get_texture("rho_d", 0.5)
            self.rho_s = props.get_texture("rho_s", 0.0)
            self.sigma = props.get_texture("sigma", 0.1)
            self.two_sided = bool(props.get("two_sided", True))
            sides = mi.BSDFFlags.FrontSide | (mi.BSDFFlags.BackSide if self.two_sided else mi.BSDFFlags.Empty)
            diffuse = mi.BSDFFlags.DiffuseReflection | sides
            glossy = mi.BSDFFlags.GlossyReflection | sides
            self.m_components = [diffuse, glossy]
            self.m_flags = diffuse | glossy

        def _params(self, si, active):
            return (self.rho_d.eval(si, active), self.rho_s.eval(si, active),
                    dr.maximum(self.sigma.eval_1(si, active), 1e-6))

        def _side(self, si):
            """-1 on a back-side hit of a two-sided BSDF (the frame is flipped), else 1 (one-sided: wi.z < 0 stays
            below the surface, and eq. 1 is zero there)."""
            if not self.two_sided:
                return mi.Float(1.0)
            return dr.select(mi.Frame3f.cos_theta(si.wi) < 0, -1.0, 1.0)

        def _mix(self, rd, rs):
            md, ms = channel_mean(rd), channel_mean(rs)
            return dr.select(md + ms > 0, ms / dr.maximum(md + ms, 1e-30), 0.0)

        def _value_pdf(self, wi, wo, rd, rs, sg, w_s):
            """f*cos(theta_d) and the sampling density of wo, both on the viewer's side (wi.z > 0)."""
            cos_v, cos_d = wi.z, wo.z
            ok = (cos_v > COS_EPS) & (cos_d > COS_EPS)
            h = dr.normalize(wi + wo)
            th = half_angle(h)
            lobe = dr.exp(-0.5 * dr.square(th / sg))
            value = rd * (cos_d / math.pi) + rs * (lobe / dr.maximum(cos_v, COS_EPS))
            ratio = dr.select(th > SMALL_ANGLE, th / dr.maximum(dr.sin(th), 1e-30), 1.0)
            pdf_h = ratio * lobe / (2.0 * math.pi * dr.square(sg))
            pdf_s = pdf_h / (4.0 * dr.maximum(dr.dot(wi, h), 1e-30))
            pdf = (1.0 - w_s) * (cos_d / math.pi) + w_s * pdf_s
            return dr.select(ok, value, 0.0), dr.select(ok, pdf, 0.0)

        def sample(self, ctx, si, sample1, sample2, active=True):
            s = self._side(si)
            wi = flip_to(si.wi, s)
            rd, rs, sg = self._params(si, active)
            w_s = self._mix(rd, rs)
            use_spec = sample1 < w_s
            wo_d = mi.warp.square_to_cosine_hemisphere(sample2)
            th = sg * dr.sqrt(-2.0 * dr.log(dr.maximum(1.0 - sample2.x, 1e-30)))
            phi = 2.0 * math.pi * sample2.y
            sin_t, cos_t = dr.sin(th), dr.cos(th)
            h = mi.Vector3f(sin_t * dr.cos(phi), sin_t * dr.sin(phi), cos_t)
            wo_s = 2.0 * dr.dot(wi, h) * h - wi
            wo = dr.select(use_spec, wo_s, wo_d)
            value, pdf = self._value_pdf(wi, wo, rd, rs, sg, w_s)
            ok = active & (pdf > 0) & (~use_spec | (th < 0.5 * math.pi))
            bs = dr.zeros(mi.BSDFSample3f)
            bs.wo = flip_to(wo, s)
            bs.pdf = dr.select(ok, pdf, 0.0)
            bs.eta = 1.0
            bs.sampled_component = dr.select(use_spec, mi.UInt32(GLOSSY), mi.UInt32(DIFFUSE))
            bs.sampled_type = dr.select(use_spec, mi.UInt32(+mi.BSDFFlags.GlossyReflection),
                                        mi.UInt32(+mi.BSDFFlags.DiffuseReflection))
            return bs, dr.select(ok, value / dr.maximum(pdf, 1e-30), 0.0)

        def eval(self, ctx, si, wo, active=True):
            s = self._side(si)
            rd, rs, sg = self._params(si, active)
            value, _ = self._value_pdf(flip_to(si.wi, s), flip_to(wo, s), rd, rs, sg, self._mix(rd, rs))
            return dr.select(active, value, 0.0)

        def pdf(self, ctx, si, wo, active=True):
            s = self._side(si)
            rd, rs, sg = self._params(si, active)
            _, pdf = self._value_pdf(flip_to(si.wi, s), flip_to(wo, s), rd, rs, sg, self._mix(rd, rs))
            return dr.select(active, pdf, 0.0)

        def eval_pdf(self, ctx, si, wo, active=True):
            s = self._side(si)
            rd, rs, sg = self._params(si, active)
            value, pdf = self._value_pdf(flip_to(si.wi, s), flip_to(wo, s), rd, rs, sg, self._mix(rd, rs))
            return dr.select(active, value, 0.0), dr.select(active, pdf, 0.0)

        def to_string(self) -> str:
            return (f"RigBSDF[rho_d={self.rho_d}, rho_s={self.rho_s}, sigma={self.sigma}, "
                    f"two_sided={self.two_sided}]")

    return RigBSDF
