r"""`gl_phong`: the contract's Phong model (docs/conventions.md section 1) as a
Mitsuba BSDF, registered from Python.

Mitsuba's `eval(ctx, si, wo)` works in the local shading frame: the shading
normal is $+z$, `si.wi` points from the surface *to the camera* and `wo` *to the
light*. phongfit's vectors point the other way, so

$$n = (0, 0, 1),\quad l = -w_o,\quad e = -w_i,\quad
  r = l - 2\langle n, l\rangle n = (-w_{o,x}, -w_{o,y}, w_{o,z}) = \mathrm{reflect}(w_o),$$

$$\max(-n\cdot l, 0) = \max(\cos\theta_o, 0),\qquad -r\cdot e = \mathrm{reflect}(w_o)\cdot w_i.$$

`eval` returns the BSDF value *times* the cosine foreshortening
$\cos\theta_o$, and a point light contributes `eval * I / d^2`. So the BSDF
value is $f = \rho_d + \rho_s \max(-r\cdot e, 0)^s / \cos\theta_o$ (the specular
term divided by the cosine), and `eval` returns

$$\rho_d \max(\cos\theta_o, 0) + \rho_s \max(\mathrm{reflect}(w_o)\cdot w_i, 0)^s.$$

No $1/\pi$: the light's intensity (or a directional light's irradiance) is the
contract's $L_d$ (= $L_s$ in one pass). The ambient term $\rho_a L_a$ is not a
BSDF term: it comes from an `area` emitter on the mesh.

Where the two cannot agree: the seed's specular term is not gated by $n\cdot l$,
so phongfit shows a highlight from a light *below* the surface; Mitsuba traces a
shadow ray there and, on a closed mesh, the surface itself occludes the light, so
it samples no light at all. (With `specular_gate` both are zero.) Between the
smooth normal and the flat triangle, near the terminator, the same happens.

Textures: `rho_d`, `rho_s` and `shininess` each take a nested texture (a
`bitmap`, evaluated at the hit point's `si.uv`; `shininess` through `eval_1`, so
one channel) in place of a value; `rho_d_scale` and `rho_s_scale` (RGB, default
1) multiply the values or the texture lookups, so that `render_mitsuba` folds a
light's colours into a pass without touching the texels.

A tangent-space normal map (`normal_map`: a raw 3-channel `bitmap` of the
decoded texels, in $[-1, 1]$) perturbs the shading normal as phongfit's renderer
does (`_texturing.perturb`): with the mesh's per-vertex world tangent and
handedness (the shape attributes `vertex_tangent`, `vertex_handedness`, from
`_tangents.tangents`) interpolated at the hit point, in the local frame
$n' = \mathrm{normalize}(m_x t + m_y\, w\,(n \times t) + m_z n)$ with $n = +z$,
and the model above takes $n'$: $\max(n'\cdot w_o, 0)$ and the reflection of
$w_o$ about $n'$.

Optional properties `light_position` and `attenuation` $(k_c, k_l, k_q)$ undo
Mitsuba's $1/d^2$ and apply the contract's $1/(k_c + k_l d + k_q d^2)$ instead,
for a render with that one point light; the default $(0, 0, 1)$ changes nothing.
"""

_REGISTERED = {"done": False}


def register_gl_phong(mi):
    """Register the `gl_phong` BSDF plugin with Mitsuba (once)."""
    if _REGISTERED["done"]:
        return
    import drjit as dr

    def _color(props, key, default):
        v = props.get(key, default)
        if isinstance(v, mi.Texture):
            return v
        if isinstance(v, (int, float)):
            v = [float(v)] * 3
        return mi.Color3f(*[float(x) for x in v]) if isinstance(v, (list, tuple)) else mi.Color3f(v)

    class GLPhong(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            self.rho_d = _color(props, "rho_d", 1.0)
            self.rho_s = _color(props, "rho_s", 1.0)
            self.rho_d_scale = _color(props, "rho_d_scale", 1.0)
            self.rho_s_scale = _color(props, "rho_s_scale", 1.0)
            self.normal_map = props.get("normal_map", None)
            s = props.get("shininess", 10.0)
            self.shininess = s if isinstance(s, mi.Texture) else mi.Float(float(s))
            self.specular_gate = bool(props.get("specular_gate", False))
            self.corrected = "light_position" in props
            if self.corrected:
                self.light_position = mi.Point3f(props.get("light_position"))
                k = props.get("attenuation", mi.ScalarVector3f(0, 0, 1))
                self.attenuation = mi.Vector3f(k)
            flags = (
                mi.BSDFFlags.DiffuseReflection
                | mi.BSDFFlags.GlossyReflection
                | mi.BSDFFlags.FrontSide
                | mi.BSDFFlags.BackSide
            )
            self.m_components = [flags]
            self.m_flags = flags

        def _normal(self, si, active):
            """The normal-mapped normal in the local shading frame (module docstring)."""
            m = self.normal_map.eval(si, active)
            t = si.to_local(mi.Vector3f(si.shape.eval_attribute_3("vertex_tangent", si, active)))
            w = si.shape.eval_attribute_1("vertex_handedness", si, active)
            b = mi.Vector3f(-t.y, t.x, 0.0) * w  # w (n x t), n = +z
            return dr.normalize(m.x * t + m.y * b + m.z * mi.Vector3f(0.0, 0.0, 1.0))

        def _value(self, si, wo, active=True):
            wi = si.wi
            if self.normal_map is None:
                cos_o = mi.Frame3f.cos_theta(wo)
                refl = mi.reflect(wo)
            else:
                n = self._normal(si, active)
                cos_o = dr.dot(n, wo)
                refl = 2.0 * cos_o * n - wo
            rho_d = self.rho_d.eval(si, active) if isinstance(self.rho_d, mi.Texture) else self.rho_d
            rho_s = self.rho_s.eval(si, active) if isinstance(self.rho_s, mi.Texture) else self.rho_s
            shininess = self.shininess.eval_1(si, active) if isinstance(self.shininess, mi.Texture) else self.shininess
            diffuse = self.rho_d_scale * rho_d * dr.maximum(cos_o, 0.0)
            x = dr.maximum(dr.dot(refl, wi), 0.0)
            if self.specular_gate:
                x = dr.select(cos_o > 0, x, 0.0)
            floor = 1e-19
            pos = x > floor
            xs = dr.select(pos, dr.exp(shininess * dr.log(dr.select(pos, x, 1.0))), 0.0)
            value = diffuse + self.rho_s_scale * rho_s * xs
            if self.corrected:
                d = si.p - self.light_position
                d2 = dr.squared_norm(d)
                dist = dr.sqrt(d2)
                k = self.attenuation
                value = value * (d2 / (k.x + k.y * dist + k.z * d2))
            return value

        def eval(self, ctx, si, wo, active=True):
            return dr.select(active, self._value(si, wo, active), 0.0)

        def pdf(self, ctx, si, wo, active=True):
            return dr.select(active, mi.warp.square_to_cosine_hemisphere_pdf(wo), 0.0)

        def eval_pdf(self, ctx, si, wo, active=True):
            return self.eval(ctx, si, wo, active), self.pdf(ctx, si, wo, active)

        def sample(self, ctx, si, sample1, sample2, active=True):
            wo = mi.warp.square_to_cosine_hemisphere(sample2)
            pdf = mi.warp.square_to_cosine_hemisphere_pdf(wo)
            bs = mi.BSDFSample3f()
            bs.wo = wo
            bs.pdf = pdf
            bs.eta = 1.0
            bs.sampled_type = mi.UInt32(+mi.BSDFFlags.GlossyReflection)
            bs.sampled_component = mi.UInt32(0)
            ok = active & (pdf > 0)
            weight = dr.select(ok, self._value(si, wo, ok) / dr.select(ok, pdf, 1.0), 0.0)
            return bs, weight

        def traverse(self, callback):
            callback.put("rho_d", self.rho_d, mi.ParamFlags.Differentiable)
            callback.put("rho_s", self.rho_s, mi.ParamFlags.Differentiable)
            callback.put("shininess", self.shininess, mi.ParamFlags.Differentiable)

        def parameters_changed(self, keys):
            pass

        def to_string(self):
            return f"GLPhong[rho_d={self.rho_d}, rho_s={self.rho_s}, shininess={self.shininess}]"

    mi.register_bsdf("gl_phong", lambda props: GLPhong(props))
    _REGISTERED["done"] = True
