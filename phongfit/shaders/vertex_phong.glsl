#version 330 core
/* Phong shading (the seed's SHADING_DE_PHONG): world position and normal are interpolated
 * (perspective-correct) and L_f is evaluated per pixel. */

/* -- Données en entrée -- */
in vec3 position;                  // model space
in vec3 normal;                    // model space
in vec2 uv;                        // texture coordinates (textured meshes)
in vec4 tangent;                   // model-space unit tangent, handedness w (normal maps)

uniform mat4 model;                // M
uniform mat3 normal_matrix;        // inverse transpose of M's 3x3
uniform mat4 view_projection;      // gluPerspective * gluLookAt
uniform vec3 eye;                  // c: the camera position, world space

/* -- Données en sortie -- */
out vec4 posInWorldSpace;           // point p (position) dans le repère monde
out vec4 normalInWorldSpace;        // normales dans le repère monde (unitaires)
out vec4 cameraPosInWorldSpace;     // caméra dans le repère monde
out vec2 uvFrag;                    // texture coordinates
out vec4 tangentInWorldSpace;       // unit at each vertex, interpolated, not renormalised

vec3 safe_normalize(vec3 x)
{
    float q = dot(x, x);
    return q > 0.0 ? x * (1.0 / sqrt(q)) : vec3(0.0);
}

void main()
{
    posInWorldSpace = model * vec4(position, 1.0);
    vec3 n = normal_matrix * normal;
    float q = dot(n, n);
    normalInWorldSpace = vec4(q > 0.0 ? n * (1.0 / sqrt(q)) : vec3(0.0), 0.0);
    cameraPosInWorldSpace = vec4(eye, 1.0);
    uvFrag = uv;
    tangentInWorldSpace = vec4(safe_normalize(mat3(model) * tangent.xyz), tangent.w);
    gl_Position = view_projection * posInWorldSpace;
}
