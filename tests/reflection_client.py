"""A reflection-only gRPC client: it knows no .proto files, only what server reflection says.

Usage: python3 tests/reflection_client.py HOST:PORT
Lists the services, resolves ope.v1.EvaluationService, and calls ListEvaluations with a
request message class built from the reflected descriptors (what `grpcurl list`, `describe`
and a call do).
"""
import sys

import grpc
from google.protobuf import descriptor_pool
from google.protobuf.message_factory import GetMessageClass
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase


def main(address: str) -> int:
    channel = grpc.insecure_channel(address)
    grpc.channel_ready_future(channel).result(timeout=10)
    database = ProtoReflectionDescriptorDatabase(channel)
    services = sorted(database.get_services())
    for name in services:
        print("service", name)
    pool = descriptor_pool.DescriptorPool(database)
    evaluation = pool.FindServiceByName("ope.v1.EvaluationService")
    for method in evaluation.methods:
        print("method", method.full_name, method.input_type.full_name, "->", method.output_type.full_name)
    list_method = evaluation.methods_by_name["ListEvaluations"]
    request_class = GetMessageClass(list_method.input_type)
    response_class = GetMessageClass(list_method.output_type)
    call = channel.unary_unary(
        "/ope.v1.EvaluationService/ListEvaluations",
        request_serializer=request_class.SerializeToString,
        response_deserializer=response_class.FromString,
    )
    response = call(request_class(page_size=10), timeout=10)
    print("ListEvaluations ok:", len(response.evaluations), "evaluations")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
