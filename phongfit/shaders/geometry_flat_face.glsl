#version 330 core
/* Face-normal flat shading ("flat_face", no counterpart in the seed): takes
 * vertex_flat_face.glsl's outputs and gives the whole triangle the provoking vertex's
 * position and camera, and the geometric normal cross(p1 - p0, p2 - p0) made unit
 * (counter-clockwise winding, as phongfit._geometry.face_normals). Pair it with
 * fragment_flat_phong.glsl. */

layout(triangles) in;
layout(triangle_strip, max_vertices = 3) out;

uniform int provoking_last;        // 1: the last vertex provokes (GL default), 0: the first

in vec4 vertexPosInWorldSpace[];
in vec4 vertexCameraPosInWorldSpace[];
in vec2 vertexUV[];

/* -- Données en sortie: those of vertex_flat_phong.glsl -- */
flat out vec4 posInWorldSpace;
flat out vec4 normalInWorldSpace;
flat out vec4 cameraPosInWorldSpace;
flat out vec2 uvProvoking;               // no normal map here (no tangent frame for the face normal)
flat out vec4 tangentInWorldSpace;
out vec2 uvFrag;

void main()
{
    vec3 p0 = vertexPosInWorldSpace[0].xyz, p1 = vertexPosInWorldSpace[1].xyz, p2 = vertexPosInWorldSpace[2].xyz;
    vec3 n = cross(p1 - p0, p2 - p0);
    float q = dot(n, n);
    n = q > 0.0 ? n * (1.0 / sqrt(q)) : vec3(0.0);
    int k = provoking_last != 0 ? 2 : 0;
    for (int i = 0; i < 3; ++i) {
        gl_Position = gl_in[i].gl_Position;
        posInWorldSpace = vertexPosInWorldSpace[k];
        normalInWorldSpace = vec4(n, 0.0);
        cameraPosInWorldSpace = vertexCameraPosInWorldSpace[k];
        uvProvoking = vertexUV[k];
        tangentInWorldSpace = vec4(0.0);
        uvFrag = vertexUV[i];
        EmitVertex();
    }
    EndPrimitive();
}
