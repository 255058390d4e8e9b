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

/* Textures (phongfit/_texturing.py): GL_LINEAR, no mipmaps, float texels, row 0 of
 * the upload = v = 0. `textured` = 0 keeps the untextured path (phong_L_f) as it is. */
uniform int textured;                         // 1: a parameter below is a texture
uniform int rho_a_textured;                   // 1: rho_a_texture in place of rho_a
uniform int rho_d_textured;
uniform int rho_s_textured;
uniform int shininess_textured;               // 1: shininess_texture's red channel is s
uniform int normal_mapped;                    // 1: the mesh's tangent-space normal map
uniform sampler2D rho_a_texture;
uniform sampler2D rho_d_texture;
uniform sampler2D rho_s_texture;
uniform sampler2D shininess_texture;
uniform sampler2D normal_map;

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

/* -- Textured materials: the lighting factors where the scheme evaluates the model,
 * the reflectance textures sampled per fragment (phongfit._texturing). -- */

/* The factor of each term, the reflectances left out (phongfit._shading.term_factors):
 * A = sum L_a, D = sum L_d max(-n.l, 0) att, S = sum L_s max(-r.e, 0)^s att. */
vec3 ambient_factor()
{
    vec3 A = vec3(0.0);
    if (ambient != 0)
        for (int i = 0; i < num_lights; ++i)
            A += L_a[i];
    return A;
}

void phong_factors(vec3 p, vec3 n, vec3 c, float s, out vec3 A, out vec3 D, out vec3 S)
{
    A = ambient_factor();
    D = vec3(0.0);
    S = vec3(0.0);
    if (diffuse == 0 && specular == 0)
        return;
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
        if (diffuse != 0) {
            vec3 term = L_d[i] * max(-n_dot_l, 0.0);
            D += attenuated[i] != 0 ? term * att : term;
        }
        if (specular != 0) {
            vec3 r = reflect(l, n);
            float x_s = max(-dot(r, e), 0.0);
            if (specular_gate != 0 && n_dot_l >= 0.0)
                x_s = 0.0;
            float power = x_s > SPECULAR_FLOOR ? exp(s * log(x_s)) : 0.0;
            vec3 term = L_s[i] * power;
            S += attenuated[i] != 0 ? term * att : term;
        }
    }
}

/* The shininess at texture coordinates uv (sampled where the scheme lights). */
float shininess_at(vec2 uv)
{
    return shininess_textured != 0 ? textureLod(shininess_texture, uv, 0.0).r : shininess;
}

/* The normal-mapped normal: the map's texel m from the frame (t, b = w (n x t), n). */
vec3 mapped_normal(vec3 n, vec4 tangent, vec2 uv)
{
    if (normal_mapped == 0)
        return n;
    vec3 m = textureLod(normal_map, uv, 0.0).xyz;
    vec3 t = tangent.xyz;
    vec3 b = tangent.w * cross(n, t);
    return safe_normalize(m.x * t + m.y * b + m.z * n);
}

/* The untextured terms, multiplied in where the factors are. */
vec3 untextured_terms(vec3 A, vec3 D, vec3 S)
{
    vec3 base = vec3(0.0);
    if (ambient != 0 && rho_a_textured == 0)
        base += rho_a * A;
    if (diffuse != 0 && rho_d_textured == 0)
        base += rho_d * D;
    if (specular != 0 && rho_s_textured == 0)
        base += rho_s * S;
    return base;
}

/* base plus the textured terms: each reflectance texture sampled at the fragment. */
vec3 textured_terms(vec3 base, vec2 uv, vec3 A, vec3 D, vec3 S)
{
    vec3 L_f = base;
    if (ambient != 0 && rho_a_textured != 0)
        L_f += texture(rho_a_texture, uv).rgb * A;
    if (diffuse != 0 && rho_d_textured != 0)
        L_f += texture(rho_d_texture, uv).rgb * D;
    if (specular != 0 && rho_s_textured != 0)
        L_f += texture(rho_s_texture, uv).rgb * S;
    return L_f;
}

/* A world tangent: through M's 3x3 (a direction on the surface), made unit. */
vec4 world_tangent(mat4 m, vec4 tangent)
{
    return vec4(safe_normalize(mat3(m) * tangent.xyz), tangent.w);
}
