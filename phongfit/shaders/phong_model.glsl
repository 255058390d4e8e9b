/* The Phong reflection model shared by the Gouraud, Phong and flat shaders;
 * phongfit.gl.read_shader pastes it in place of the include line of each shader
 * (GLSL 330 core has no include directive of its own). */
/* -- The Phong reflection model (docs/conventions.md section 1) --
 * l: from the light TO p; e: from the eye TO p; r = reflect(l, n).
 * Orthographic cameras (section 8): e is the view direction, the same at every p.
 * Operation order follows phongfit/_shading.py, so that float32 rounding agrees. */
const int MAX_LIGHTS = 8;
const int POINT_LIGHT = 0;
const int DIRECTIONAL_LIGHT = 1;
const float SPECULAR_FLOOR = 1.0842022e-19;  // sqrt(FLT_MIN): below it, max(-r.e, 0) counts as 0

uniform vec3 rho_a;
uniform vec3 rho_d;
uniform vec3 rho_s;
uniform float shininess;                      // s

uniform int num_lights;
uniform int light_type[MAX_LIGHTS];           // POINT_LIGHT or DIRECTIONAL_LIGHT
uniform vec3 light_position[MAX_LIGHTS];      // point lights
uniform vec3 light_direction[MAX_LIGHTS];     // directional lights: the way the light travels
uniform vec3 L_a[MAX_LIGHTS];
uniform vec3 L_d[MAX_LIGHTS];
uniform vec3 L_s[MAX_LIGHTS];
uniform vec3 attenuation[MAX_LIGHTS];         // (k_c, k_l, k_q); (1, 0, 0) = none
uniform int attenuated[MAX_LIGHTS];           // 0: skip the division, as the JAX side does

uniform int ambient;                          // components: 1 = term on
uniform int diffuse;
uniform int specular;
uniform int specular_gate;                    // 1: specular = 0 where dot(n, l) >= 0

uniform int orthographic;                     // 1: e = view_dir everywhere (glOrtho)
uniform vec3 view_dir;                        // unit, from the eye towards the target

vec3 safe_normalize(vec3 x)
{
    float q = dot(x, x);
    return q > 0.0 ? x * (1.0 / sqrt(q)) : vec3(0.0);
}

vec3 phong_L_f(vec3 p, vec3 n, vec3 c)
{
    vec3 L_f = vec3(0.0);
    if (ambient != 0) {
        vec3 sum_L_a = vec3(0.0);
        for (int i = 0; i < num_lights; ++i)
            sum_L_a += L_a[i];
        L_f += rho_a * sum_L_a;
    }
    if (diffuse == 0 && specular == 0)
        return L_f;
    vec3 e = orthographic != 0 ? view_dir : safe_normalize(p - c);
    for (int i = 0; i < num_lights; ++i) {
        vec3 l;
        float att = 1.0;
        if (light_type[i] == POINT_LIGHT) {
            vec3 d = p - light_position[i];
            l = safe_normalize(d);
            if (attenuated[i] != 0) {
                float dist = sqrt(dot(d, d));
                att = 1.0 / (attenuation[i].x + attenuation[i].y * dist + attenuation[i].z * dist * dist);
            }
        } else {
            l = safe_normalize(light_direction[i]);
        }
        float n_dot_l = dot(n, l);
        vec3 term = vec3(0.0);
        if (diffuse != 0)
            term += rho_d * L_d[i] * max(-n_dot_l, 0.0);
        if (specular != 0) {
            vec3 r = reflect(l, n);
            float x_s = max(-dot(r, e), 0.0);
            if (specular_gate != 0 && n_dot_l >= 0.0)
                x_s = 0.0;
            float power = x_s > SPECULAR_FLOOR ? exp(shininess * log(x_s)) : 0.0;  // pow(0, s) = 0
            term += rho_s * L_s[i] * power;
        }
        if (attenuated[i] != 0)
            term *= att;
        L_f += term;
    }
    return L_f;
}
